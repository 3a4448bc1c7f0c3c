//! The scripted expert (placeholder filled below).

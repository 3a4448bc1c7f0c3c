//! Where batches come from: the sample contract ([`source`]: `Batch`, `Sampling`,
//! `BatchSource`), the batch formats ([`batch`]: n-step transitions, [`sequences`]:
//! sub-sequences), the replay client ([`replay_client`]) and the synthetic tasks and
//! sources of the tests and benchmarks ([`synthetic`]).

pub mod batch;
pub mod replay_client;
pub mod sequences;
pub mod source;
pub mod synthetic;

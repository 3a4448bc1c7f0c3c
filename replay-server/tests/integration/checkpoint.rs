//! Checkpoint round trips: sequential (with truncations, restarts and gaps, then the
//! stream goes on against the restored table), torn files skipped, and checkpoints taken
//! while another thread inserts and samples; the insert journal between checkpoints (a
//! crash loses only what it had not written, a torn tail is cut off, a torn newest
//! checkpoint falls back to the older one plus the journal).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::common;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use common::{Driver, Reference, check_transitions, spec};
use mmrl_replay::checkpoint::{Checkpointer, restore};
use mmrl_replay::config::RateLimiterConfig;
use mmrl_replay::journal::{self, AfterReplay, Journal, ReplayInfo};
use mmrl_replay::{ReplayConfig, Table};
use mmrl_shared::batch::BatchView;
use mmrl_shared::wire::{SCHEMA_VERSION, SampleRequest, sample_kind};

fn dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mmrl-replay-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn config(capacity: u64) -> ReplayConfig {
    ReplayConfig {
        capacity,
        n_step: 3,
        workers: 2,
        rate_limiter: RateLimiterConfig {
            min_size_to_sample: 1,
            ..Default::default()
        },
        ..Default::default()
    }
}

fn transitions(table: &Table, batch: u32) -> SampleRequest {
    SampleRequest {
        schema_version: SCHEMA_VERSION,
        kind: sample_kind::TRANSITIONS,
        batch,
        n_step: 3,
        sequence_len: 0,
        timeout_ms: 0,
        gamma: 0.9,
        modalities: 0,
        request_id: 1,
        layout_hash: table.spec().layout_hash,
    }
}

fn check_against(table: &Table, reference: &Reference) {
    assert_eq!(table.next_id(), reference.next_id());
    assert_eq!(table.item_keys(), reference.items());
    let req = transitions(table, 32);
    let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
    table.sample_into(&req, &mut out).unwrap();
    check_transitions(reference, &BatchView::parse(&out).unwrap(), 3, 0.9);
}

#[test]
fn sequential_round_trip_then_the_stream_goes_on() {
    let folder = dir("sequential");
    let spec = spec(3);
    let table = Table::new(spec, &config(40)).unwrap();
    let mut driver = Driver::new(77, 3, 2, Reference::new(40, 3, 3), spec);
    let mut checkpointer = Checkpointer::new(&folder, None).unwrap();
    for _ in 0..150 {
        driver.event(&table);
    }
    let first = checkpointer.write(&table).unwrap();
    assert_eq!(
        (first.from, first.cut),
        (table.next_id() - 40, table.next_id())
    );
    for _ in 0..30 {
        driver.event(&table);
    }
    let second = checkpointer.write(&table).unwrap();
    assert_eq!(second.from, first.cut, "incremental: only the new steps");
    assert!(second.bytes < first.bytes);
    let at_second = driver.clone();
    let counters = table.limiter_counters();
    let stats = table.stats();

    let (restored, info) = restore(&folder, spec, &config(40)).unwrap().unwrap();
    assert_eq!(
        (info.seq, info.cut, info.skipped),
        (second.seq, second.cut, 0)
    );
    assert_eq!(restored.limiter_counters(), counters);
    assert_eq!(restored.stats(), stats);
    check_against(&restored, &at_second.reference);

    // The actors go on where they were; the restored table follows the reference.
    let mut resumed = at_second;
    for event in 0..200 {
        resumed.event(&restored);
        if event % 10 == 0 {
            check_against(&restored, &resumed.reference);
        }
    }
    std::fs::remove_dir_all(&folder).unwrap();
}

#[test]
fn torn_checkpoints_are_detected_and_skipped() {
    let folder = dir("torn");
    let spec = spec(2);
    let table = Table::new(spec, &config(30)).unwrap();
    let mut driver = Driver::new(5, 2, 1, Reference::new(30, 3, 2), spec);
    let mut checkpointer = Checkpointer::new(&folder, None).unwrap();
    for _ in 0..60 {
        driver.event(&table);
    }
    let first = checkpointer.write(&table).unwrap();
    let at_first = driver.reference.clone();
    for _ in 0..10 {
        driver.event(&table);
    }
    let second = checkpointer.write(&table).unwrap();
    let second_path = folder.join(format!("ckpt-{:010}.ckpt", second.seq));
    let good = std::fs::read(&second_path).unwrap();

    // A flipped byte in the middle.
    let mut flipped = good.clone();
    flipped[good.len() / 2] ^= 0x40;
    std::fs::write(&second_path, &flipped).unwrap();
    let (restored, info) = restore(&folder, spec, &config(30)).unwrap().unwrap();
    assert_eq!(
        (info.seq, info.cut, info.skipped),
        (first.seq, first.cut, 1)
    );
    check_against(&restored, &at_first);

    // Truncated (a crash mid-write that still got renamed).
    std::fs::write(&second_path, &good[..good.len() - 9]).unwrap();
    let (_, info) = restore(&folder, spec, &config(30)).unwrap().unwrap();
    assert_eq!(info.seq, first.seq);

    // The older file torn: the newer one needs it for its chain, so nothing restores.
    std::fs::write(&second_path, &good).unwrap();
    let first_path = folder.join(format!("ckpt-{:010}.ckpt", first.seq));
    let first_good = std::fs::read(&first_path).unwrap();
    let mut older = first_good.clone();
    older[100] ^= 1;
    std::fs::write(&first_path, &older).unwrap();
    assert!(
        second.from > second.cut - 30,
        "the second file alone does not cover the window"
    );
    assert!(restore(&folder, spec, &config(30)).unwrap().is_none());

    // Another table's checkpoint is refused by name, not silently mixed in.
    std::fs::write(&first_path, &first_good).unwrap();
    assert!(restore(&folder, spec, &config(30)).unwrap().is_some());
    let err = restore(&folder, spec, &config(31)).unwrap_err().to_string();
    assert!(err.contains("capacity"), "{err}");
    std::fs::remove_dir_all(&folder).unwrap();
}

#[test]
fn checkpoints_under_concurrent_inserts_and_samples() {
    let folder = dir("concurrent");
    let spec = spec(3);
    let capacity = 300;
    let table = Arc::new(Table::new(spec, &config(capacity)).unwrap());
    let stop = Arc::new(AtomicBool::new(false));
    let inserter = {
        let (table, stop) = (Arc::clone(&table), Arc::clone(&stop));
        std::thread::spawn(move || {
            let mut driver = Driver::new(99, 3, 2, Reference::new(capacity, 3, 3), spec);
            driver.steps_only = true;
            while !stop.load(Ordering::Relaxed) {
                driver.event(&table);
            }
        })
    };
    let sampler = {
        let (table, stop) = (Arc::clone(&table), Arc::clone(&stop));
        std::thread::spawn(move || {
            let req = transitions(&table, 16);
            let mut out = vec![0u8; table.response_bytes(&req).unwrap()];
            let mut served = 0u64;
            while !stop.load(Ordering::Relaxed) {
                if table.sample_into(&req, &mut out).is_ok() {
                    served += 1;
                }
            }
            served
        })
    };
    let mut checkpointer = Checkpointer::new(&folder, None).unwrap();
    let mut infos = Vec::new();
    while infos.len() < 6 {
        std::thread::sleep(std::time::Duration::from_millis(15));
        let info = checkpointer.write(&table).unwrap();
        if infos
            .last()
            .is_none_or(|last: &mmrl_replay::checkpoint::CheckpointInfo| info.cut > last.cut)
        {
            infos.push(info);
        }
    }
    // The inserter goes on past the last cut (on a loaded host it may need a moment).
    let last_cut = infos.last().map_or(0, |info| info.cut);
    let waited = std::time::Instant::now();
    while table.next_id() <= last_cut && waited.elapsed() < std::time::Duration::from_secs(30) {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    stop.store(true, Ordering::Relaxed);
    inserter.join().unwrap();
    let served = sampler.join().unwrap();
    assert!(
        served > 0,
        "the sampler was served while checkpoints were written"
    );
    let last = *infos.last().unwrap();
    assert!(
        table.next_id() > last.cut,
        "inserts went on past the last checkpoint"
    );
    assert!(last.cut > capacity, "the ring wrapped");

    let (restored, info) = restore(&folder, spec, &config(capacity)).unwrap().unwrap();
    assert_eq!((info.seq, info.cut), (last.seq, last.cut));
    // Replay the same stream sequentially up to the cut: the restored table must equal it.
    let replay_table = Table::new(spec, &config(capacity)).unwrap();
    let mut replay = Driver::new(99, 3, 2, Reference::new(capacity, 3, 3), spec);
    replay.steps_only = true;
    while replay.reference.next_id() < last.cut {
        replay.event(&replay_table);
    }
    check_against(&restored, &replay.reference);
    let (a, b) = (restored.limiter_counters(), replay_table.limiter_counters());
    assert_eq!((a.inserts, a.deletes), (b.inserts, b.deletes));
    assert_eq!(restored.stats().inserts, last.cut);
    std::fs::remove_dir_all(&folder).unwrap();
}

fn journal_files(folder: &std::path::Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(folder)
        .unwrap()
        .map(|entry| entry.unwrap().path())
        .filter(|path| path.extension().is_some_and(|ext| ext == "log"))
        .collect();
    files.sort();
    files
}

/// Restores `folder` as a restarting server would: the newest checkpoint (or an empty
/// table), then the journal.
fn restart(folder: &std::path::Path, capacity: u64) -> (Table, ReplayInfo) {
    let config = config(capacity);
    let table = match restore(folder, spec(3), &config).unwrap() {
        Some((table, _)) => table,
        None => Table::new(spec(3), &config).unwrap(),
    };
    let info = journal::replay(folder, &table, AfterReplay::Tidy).unwrap();
    (table, info)
}

#[test]
fn a_crash_after_the_last_checkpoint_loses_only_what_the_journal_had_not_written() {
    let folder = dir("journal-crash");
    let spec = spec(3);
    let table = Table::new(spec, &config(40)).unwrap();
    // Dead actors and gaps too: their truncations are journaled with the steps.
    let mut driver = Driver::new(31, 3, 2, Reference::new(40, 3, 3), spec);
    let mut checkpointer = Checkpointer::new(&folder, None).unwrap();
    let mut journal = Journal::start(&folder, &table).unwrap();
    for round in 0..12 {
        for _ in 0..25 {
            driver.event(&table);
        }
        journal.append(&table).unwrap();
        if round % 4 == 3 {
            checkpointer.write(&table).unwrap();
            journal.follow_checkpoints(checkpointer.cuts()).unwrap();
        }
    }
    for _ in 0..17 {
        driver.event(&table);
    }
    journal.append(&table).unwrap();
    let checkpointed = checkpointer.write(&table).unwrap();
    journal.follow_checkpoints(checkpointer.cuts()).unwrap();
    for _ in 0..30 {
        driver.event(&table);
    }
    let appended = journal.append(&table).unwrap();
    assert!(appended.steps > 0 && appended.lapped == 0, "{appended:?}");
    let at_append = driver.clone();
    // Steps after the last append: a crash loses these (at most one journal period).
    for _ in 0..9 {
        driver.event(&table);
    }
    drop(journal);

    let (restored, replayed) = restart(&folder, 40);
    assert_eq!(restored.next_id(), at_append.reference.next_id());
    assert_eq!(
        replayed.steps,
        at_append.reference.next_id() - checkpointed.cut,
        "{replayed:?}"
    );
    assert!(!replayed.stopped_early, "{replayed:?}");
    check_against(&restored, &at_append.reference);
    assert!(restored.check_consistency().is_consistent());

    // The stream goes on against the restored table, journaled again.
    let mut journal = Journal::start(&folder, &restored).unwrap();
    let mut resumed = at_append;
    for event in 0..120 {
        resumed.event(&restored);
        if event % 30 == 29 {
            journal.append(&restored).unwrap();
            check_against(&restored, &resumed.reference);
        }
    }
    drop(journal);
    let (again, _) = restart(&folder, 40);
    check_against(&again, &resumed.reference);
    std::fs::remove_dir_all(&folder).unwrap();
}

#[test]
fn without_any_checkpoint_the_journal_alone_restores_the_table() {
    let folder = dir("journal-only");
    let spec = spec(3);
    let table = Table::new(spec, &config(50)).unwrap();
    let mut driver = Driver::new(8, 2, 2, Reference::new(50, 3, 3), spec);
    let _checkpointer = Checkpointer::new(&folder, None).unwrap();
    let mut journal = Journal::start(&folder, &table).unwrap();
    for _ in 0..5 {
        for _ in 0..30 {
            driver.event(&table);
        }
        journal.append(&table).unwrap();
    }
    drop(journal);
    assert!(restore(&folder, spec, &config(50)).unwrap().is_none());
    let (restored, replayed) = restart(&folder, 50);
    assert_eq!(replayed.steps, driver.reference.next_id());
    check_against(&restored, &driver.reference);
    std::fs::remove_dir_all(&folder).unwrap();
}

#[test]
fn a_torn_journal_tail_is_cut_off_and_never_mixed_with_the_next_life() {
    let folder = dir("journal-torn");
    let spec = spec(3);
    let table = Table::new(spec, &config(60)).unwrap();
    let mut driver = Driver::new(12, 2, 2, Reference::new(60, 3, 3), spec);
    driver.steps_only = true;
    let _checkpointer = Checkpointer::new(&folder, None).unwrap();
    let mut journal = Journal::start(&folder, &table).unwrap();
    for _ in 0..40 {
        driver.event(&table);
    }
    journal.append(&table).unwrap();
    let at_first = driver.clone();
    let file = journal_files(&folder).pop().unwrap();
    let first_len = std::fs::metadata(&file).unwrap().len();
    for _ in 0..40 {
        driver.event(&table);
    }
    journal.append(&table).unwrap();
    drop(journal);
    // A crash in the middle of the second append's write.
    let full = std::fs::read(&file).unwrap();
    let torn_len = first_len + (full.len() as u64 - first_len) / 2;
    std::fs::write(&file, &full[..torn_len as usize]).unwrap();

    let (restored, replayed) = restart(&folder, 60);
    assert!(replayed.stopped_early, "{replayed:?}");
    check_against(&restored, &at_first.reference);
    assert_eq!(
        std::fs::metadata(&file).unwrap().len(),
        first_len,
        "the torn chunk is cut off"
    );

    // The next life writes other steps under the same ids; a second crash restores them,
    // never the first life's torn ones.
    let mut journal = Journal::start(&folder, &restored).unwrap();
    let mut next_life = at_first;
    next_life.rng = mmrl_replay::selector::SplitMix64(999);
    for _ in 0..50 {
        next_life.event(&restored);
    }
    journal.append(&restored).unwrap();
    drop(journal);
    let (again, replayed) = restart(&folder, 60);
    assert!(!replayed.stopped_early, "{replayed:?}");
    check_against(&again, &next_life.reference);

    // A flipped byte inside a chunk is refused the same way.
    let last = journal_files(&folder).pop().unwrap();
    let mut bytes = std::fs::read(&last).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&last, &bytes).unwrap();
    let (_, replayed) = restart(&folder, 60);
    assert!(replayed.stopped_early, "{replayed:?}");
    std::fs::remove_dir_all(&folder).unwrap();
}

#[test]
fn with_the_newest_checkpoint_torn_the_older_one_and_the_journal_restore_everything() {
    let folder = dir("journal-fallback");
    let spec = spec(3);
    let table = Table::new(spec, &config(40)).unwrap();
    let mut driver = Driver::new(21, 3, 2, Reference::new(40, 3, 3), spec);
    let mut checkpointer = Checkpointer::new(&folder, None).unwrap();
    let mut journal = Journal::start(&folder, &table).unwrap();
    let mut written = Vec::new();
    for _ in 0..3 {
        for _ in 0..40 {
            driver.event(&table);
        }
        journal.append(&table).unwrap();
        written.push(checkpointer.write(&table).unwrap());
        journal.follow_checkpoints(checkpointer.cuts()).unwrap();
    }
    for _ in 0..25 {
        driver.event(&table);
    }
    journal.append(&table).unwrap();
    drop(journal);
    let newest = folder.join(format!("ckpt-{:010}.ckpt", written[2].seq));
    let mut bytes = std::fs::read(&newest).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x01;
    std::fs::write(&newest, &bytes).unwrap();

    let (_, info) = restore(&folder, spec, &config(40)).unwrap().unwrap();
    assert_eq!(info.seq, written[1].seq, "the older checkpoint");
    let (restored, replayed) = restart(&folder, 40);
    assert_eq!(replayed.steps, driver.reference.next_id() - written[1].cut);
    check_against(&restored, &driver.reference);
    std::fs::remove_dir_all(&folder).unwrap();
}

#[test]
fn a_journal_outrun_by_the_inserts_pauses_until_the_next_checkpoint_and_restores_from_it() {
    let folder = dir("journal-lapped");
    let spec = spec(3);
    let table = Table::new(spec, &config(40)).unwrap();
    let mut driver = Driver::new(44, 2, 2, Reference::new(40, 3, 3), spec);
    let mut checkpointer = Checkpointer::new(&folder, None).unwrap();
    let mut journal = Journal::start(&folder, &table).unwrap();
    for _ in 0..30 {
        driver.event(&table);
    }
    journal.append(&table).unwrap();
    // More steps than the table holds between two appends: the journal lapped.
    for _ in 0..120 {
        driver.event(&table);
    }
    let lapped = journal.append(&table).unwrap();
    assert!(lapped.lapped > 0 && lapped.paused, "{lapped:?}");
    for _ in 0..10 {
        driver.event(&table);
    }
    let paused = journal.append(&table).unwrap();
    assert!(paused.paused && paused.steps == 0, "{paused:?}");

    // The next checkpoint: the journal resumes at its cut.
    let checkpointed = checkpointer.write(&table).unwrap();
    journal.follow_checkpoints(checkpointer.cuts()).unwrap();
    for _ in 0..25 {
        driver.event(&table);
    }
    let resumed = journal.append(&table).unwrap();
    assert!(!resumed.paused && resumed.lapped == 0, "{resumed:?}");
    assert_eq!(resumed.steps, driver.reference.next_id() - checkpointed.cut);
    drop(journal);
    let (restored, replayed) = restart(&folder, 40);
    assert_eq!(replayed.steps, resumed.steps);
    check_against(&restored, &driver.reference);
    std::fs::remove_dir_all(&folder).unwrap();
}

/// A valid step of `spec` (zero frame, proprio and action) at `index` of `episode` of
/// stream `key`.
fn plain_step(
    spec: &mmrl_shared::wire::EnvSpec,
    key: (u32, u32),
    episode: u64,
    index: u32,
    flags: u8,
) -> (mmrl_shared::wire::StepHeader, Vec<u8>) {
    use mmrl_shared::wire::step_flags;
    let header = mmrl_shared::wire::StepHeader {
        actor: key.0,
        env_slot: key.1,
        episode,
        step_index: index,
        layout_hash: spec.layout_hash,
        reward: if index == 0 { 0.0 } else { 1.0 },
        discount: if flags & step_flags::TERMINAL != 0 {
            0.0
        } else {
            1.0
        },
        flags,
        ..mmrl_shared::wire::StepHeader::versioned()
    };
    (header, vec![0u8; spec.step_layout().total])
}

#[test]
fn a_restored_table_knows_a_step_sent_again_and_stores_it_once() {
    use mmrl_replay::InsertError;
    use mmrl_shared::wire::step_flags;
    let folder = dir("repeats");
    let spec = spec(3);
    let table = Table::new(spec, &config(40)).unwrap();
    // Stream (0, 0) has episode 5 open at step 4; stream (1, 0) closed episode 9 at step 2.
    let mut sent = Vec::new();
    for index in 0..5 {
        let flags = if index == 0 { step_flags::FIRST } else { 0 };
        sent.push(plain_step(&spec, (0, 0), 5, index, flags));
    }
    for (index, flags) in [(0, step_flags::FIRST), (1, 0), (2, step_flags::TERMINAL)] {
        sent.push(plain_step(&spec, (1, 0), 9, index, flags));
    }
    for (header, payload) in &sent {
        table.insert(header, payload).unwrap();
    }
    Checkpointer::new(&folder, None)
        .unwrap()
        .write(&table)
        .unwrap();
    let (restored, _) = restore(&folder, spec, &config(40)).unwrap().unwrap();

    // Every step comes again (a host's resend to the restarted hub): each is a repeat;
    // nothing is stored twice and no episode is cut.
    for (header, payload) in &sent {
        assert_eq!(restored.insert(header, payload), Err(InsertError::Repeat));
    }
    let stats = restored.stats();
    assert_eq!(
        (stats.inserts, stats.repeats_dropped, stats.rejected),
        (8, 8, 0)
    );
    assert!(restored.check_consistency().is_consistent());
    // The open episode goes on at its next step; the closed stream starts its next one.
    let (header, payload) = plain_step(&spec, (0, 0), 5, 5, 0);
    restored.insert(&header, &payload).unwrap();
    let (header, payload) = plain_step(&spec, (1, 0), 10, 0, step_flags::FIRST);
    restored.insert(&header, &payload).unwrap();
    assert_eq!(restored.next_id(), 10);

    // The count of repeats and the closed episodes survive the next checkpoint too.
    Checkpointer::new(&folder, None)
        .unwrap()
        .write(&restored)
        .unwrap();
    let (again, _) = restore(&folder, spec, &config(40)).unwrap().unwrap();
    assert_eq!(again.stats().repeats_dropped, 8);
    let (header, payload) = &sent[7];
    assert_eq!(again.insert(header, payload), Err(InsertError::Repeat));
    std::fs::remove_dir_all(&folder).unwrap();
}

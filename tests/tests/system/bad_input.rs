//! Bad input end to end: a misbehaving actor process publishing into a real replay server
//! process (`mmrl-replay`) over real shared memory is refused step by step, every refusal
//! is counted under its reason in the replay's stats (the `replay_stats` service the
//! launcher and the learner turn into metrics) and in its log, nothing of it is stored
//! (checked by sampling through the real `sample` service), and the server goes on
//! storing and serving good data; and steps sent a second time by another process (as a
//! restarted hub bridge sends what its host had not seen acknowledged) are stored once.
//! Config fuzzing through the launcher is in `config_fuzz.rs`.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use crate::support;

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Duration;

use mmrl_shared::ipc::RunLimits;
use mmrl_shared::validate::Rejection;
use mmrl_tests::{proprio_value, real_size_spec};
use support::{Observer, PEER, ReplayServer, Scratch, TestRun, finish};

/// Rejection codes (`Rejection::code`) the misbehaving actor provokes, 25 each.
const PROVOKED: [&str; 5] = [
    "dropped_nan_reward",
    "dropped_nan_proprio",
    "dropped_action_bounds",
    "dropped_layout_hash",
    "dropped_episode_order",
];

fn by_reason(stats: &mmrl_shared::wire::ReplayStats) -> BTreeMap<&'static str, u64> {
    (0..mmrl_shared::validate::REJECTION_KINDS)
        .filter(|&code| stats.rejected_by_reason[code] > 0)
        .map(|code| (Rejection::name_of(code), stats.rejected_by_reason[code]))
        .chain(
            (mmrl_shared::validate::REJECTION_KINDS..stats.rejected_by_reason.len())
                .filter(|&slot| stats.rejected_by_reason[slot] > 0)
                .map(|slot| ("table_refusal", stats.rejected_by_reason[slot])),
        )
        .collect()
}

/// Checks a sampled batch holds only the good steps of actor 0's stream: transitions
/// from good step `s` to good step `s + 1` (n-step 1), with `s`'s proprio and `s + 1`'s
/// reward, the stream's one `action` value everywhere, all finite.
fn assert_only_good_transitions(sampled: &support::Sampled, good: u64, action: f32) {
    assert!(sampled.ok(), "batch status {}", sampled.header.status);
    let (shape, rewards) = sampled.f32s("reward");
    let (_, proprio) = sampled.f32s("proprio");
    let (_, next_proprio) = sampled.f32s("next_proprio");
    let (_, actions) = sampled.f32s("action");
    let batch = shape[0];
    let width = proprio.len() / batch;
    assert!(
        actions.iter().all(|&a| a == action),
        "an action other than the good one was stored: {actions:?}"
    );
    for row in 0..batch {
        let p = &proprio[row * width..(row + 1) * width];
        let step = p[0] as u64;
        assert!(
            step < good,
            "row {row}: step number {step} was never sent as a good step"
        );
        for (i, &value) in p.iter().enumerate() {
            assert_eq!(
                value,
                proprio_value(0, step, i),
                "row {row}: proprio {i} of step {step}"
            );
        }
        let next = &next_proprio[row * width..(row + 1) * width];
        for (i, &value) in next.iter().enumerate() {
            assert_eq!(
                value,
                proprio_value(0, step + 1, i),
                "row {row}: next proprio {i}"
            );
        }
        assert_eq!(
            rewards[row],
            (step + 1) as f32,
            "row {row}: the reward of step {}",
            step + 1
        );
    }
}

/// A real replay server for a run of its own (real-size spec, room for 2 actors), and an
/// observer that has seen its first stats. Bound in this order, they drop observer first.
fn serve(name: &str) -> (TestRun, Scratch, ReplayServer, Observer) {
    let run = TestRun::new(name);
    let scratch = Scratch::new(name);
    let spec = real_size_spec(42).unwrap();
    let limits = RunLimits {
        actors: 2,
        evaluators: 0,
    };
    let replay = ReplayServer::start(&run, &spec, limits, &scratch.0);
    let mut observer = Observer::join(&run, spec, limits);
    assert!(
        observer.wait_stats(Duration::from_secs(30), |_| true),
        "the replay server published no stats:\n{}",
        replay.log_text()
    );
    (run, scratch, replay, observer)
}

/// Publishes `actor`'s first `count` peer steps from a process of its own (node
/// `actor-<actor>`, as an actor or the hub bridge for a remote actor), which stays
/// `linger_ms` after its last step, and waits for it to end.
fn publish(run: &str, actor: u32, count: u64, linger_ms: u64) {
    let peer = Command::new(PEER)
        .args(["publish", "--run", run, "--actor", &actor.to_string()])
        .args(["--count", &count.to_string()])
        .args(["--node", &format!("actor-{actor}")])
        .args(["--linger-ms", &linger_ms.to_string()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let out = finish(peer, Duration::from_secs(60));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_misbehaving_actor_is_refused_and_counted_per_reason_and_the_replay_goes_on_serving_good_data()
{
    let (run, _scratch, mut replay, mut observer) = serve("misbehave");

    // The misbehaving actor: 81 good steps, 25 each of NaN reward, infinite proprio,
    // out-of-range action, another run's layout, and steps after its episode's end.
    let out = Command::new(PEER)
        .args([
            "misbehave",
            "--run",
            &run,
            "--actor",
            "0",
            "--good",
            "40",
            "--per-kind",
            "25",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("good 81 bad 125"), "{stdout}");
    let settled = observer.wait_stats(Duration::from_secs(30), |s| {
        s.inserts == 81 && s.rejected == 125
    });
    let stats = observer.latest.unwrap();
    assert!(
        settled,
        "inserts {} rejected {} ({:?})",
        stats.inserts,
        stats.rejected,
        by_reason(&stats)
    );
    let expected: BTreeMap<&str, u64> = PROVOKED.iter().map(|&name| (name, 25)).collect();
    assert_eq!(
        by_reason(&stats),
        expected,
        "every bad step counted once, under its own reason"
    );
    assert_eq!(stats.size, 81, "only the good steps are stored");

    // Nothing bad was stored: every sampled transition is made of good steps.
    let sampled = observer.sample(64);
    // The misbehaving actor's good action is the middle of each bound: 0 here.
    assert_only_good_transitions(&sampled, 81, 0.0);

    // The server goes on: a well-behaved actor's steps are all stored, nothing refused.
    publish(&run, 1, 200, 3000);
    assert!(
        observer.wait_stats(Duration::from_secs(30), |s| s.inserts == 281),
        "{:?}",
        observer.latest
    );
    let stats = observer.latest.unwrap();
    assert_eq!((stats.rejected, stats.size), (125, 281));
    assert!(observer.sample(64).ok(), "sampling after the bad actor");

    // The counts are in the replay's log, under their metric names.
    let (clean, log) = replay.stop();
    let log = support::strip_ansi(&log);
    assert!(clean, "the replay server did not exit cleanly:\n{log}");
    let last_stats = log
        .lines()
        .rfind(|line| line.contains("replay stats"))
        .unwrap_or_else(|| panic!("no stats line in the log:\n{log}"));
    for name in PROVOKED {
        assert!(
            last_stats.contains(&format!("{name}=25")),
            "{name}=25 missing from {last_stats}"
        );
    }
    assert!(last_stats.contains("rejected=125"), "{last_stats}");
}

#[test]
fn steps_sent_again_by_another_process_are_dropped_as_repeats_and_stored_once() {
    let (run, _scratch, mut replay, mut observer) = serve("resend");
    // 2.5 episodes of actor 0; its third episode is open at step 49 when it ends.
    let first = 2 * mmrl_tests::EPISODE_LEN + mmrl_tests::EPISODE_LEN / 2;
    publish(&run, 0, first, 500);
    assert!(
        observer.wait_stats(Duration::from_secs(30), |s| s.inserts == first),
        "{:?}\n{}",
        observer.latest,
        replay.log_text()
    );
    // Another process sends all of it again, and the rest of the third episode: the
    // 250 steps held are repeats; the other 50 continue the open episode, or (once the
    // replay has closed the first process's episode as truncated) are refused as out of
    // order. Either way no step is stored twice and none is lost unaccounted.
    let again = 3 * mmrl_tests::EPISODE_LEN;
    publish(&run, 0, again, 500);
    let settled = observer.wait_stats(Duration::from_secs(30), |s| {
        s.repeats_dropped == first && s.inserts + s.rejected == again
    });
    let stats = observer.latest.unwrap();
    assert!(
        settled,
        "repeats {} inserts {} rejected {} ({:?})\n{}",
        stats.repeats_dropped,
        stats.inserts,
        stats.rejected,
        by_reason(&stats),
        replay.log_text()
    );
    assert!(stats.inserts >= first, "{stats:?}");
    // Every stored step is a good transition of the stream, in order, once.
    assert_only_good_transitions(
        &observer.sample(64),
        stats.inserts,
        mmrl_tests::PUBLISH_ACTION,
    );
    let (clean, log) = replay.stop();
    let log = support::strip_ansi(&log);
    assert!(clean, "the replay server did not exit cleanly:\n{log}");
    assert!(log.contains("replay/dropped_repeat"), "{log}");
}

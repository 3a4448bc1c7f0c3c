//! Learning test, in-process: MERL with the CPU preset learns the two-modality
//! drawn-target task (`mmrl_learner::data::synthetic`) from random-action data and earns
//! clearly more on fresh contexts than the random policy, and more than the best policy
//! that ignores either modality.
//!
//! Batches are fed directly to the agent. The multi-process version (the same kind of
//! data inserted into a real `mmrl-replay` and sampled over iceoryx2 by a real
//! `mmrl-learner` process) is `replay_learning.rs` beside this file.

use std::path::Path;
use std::time::Instant;

use mmrl_learner::agent::Agent;
use mmrl_learner::agents::merl::MerlAgent;
use mmrl_learner::config::{AgentConfig, LearnerConfig};
use mmrl_learner::data::synthetic::DrawnTargetTask;
use tch::{Device, Kind};

#[test]
fn merl_learns_a_task_that_needs_both_modalities() {
    let threads = std::env::var("MMRL_TEST_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1);
    tch::set_num_threads(threads);
    let preset = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/merl-cpu.toml");
    let config = LearnerConfig::from_file(&preset).unwrap();
    let AgentConfig::Merl(merl) = config.agent else {
        panic!("merl-cpu is not a merl preset")
    };
    let updates: u64 = std::env::var("MMRL_LEARNING_UPDATES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(800);
    let task = DrawnTargetTask::default();
    let data = task.random_dataset(8192, 11);
    let mut agent = MerlAgent::new(&merl, &task.dims(), Device::Cpu, 3).unwrap();
    let fresh = task.contexts(2000, 12);
    let evaluate = |agent: &MerlAgent| {
        let action = agent.act(&fresh.obs).unwrap();
        task.reward(&fresh, &action)
            .mean(Kind::Float)
            .double_value(&[])
    };
    let start = Instant::now();
    let before = evaluate(&agent);
    for update in 0..updates {
        tch::manual_seed(1000 + update as i64);
        let batch = task.sample(&data, merl.ddpg.batch_size as i64);
        let metrics = agent.update_transitions(&batch).unwrap();
        if update % 250 == 0 {
            println!(
                "update {update}: {metrics:?} eval {:.3} ({:.1}s)",
                evaluate(&agent),
                start.elapsed().as_secs_f64()
            );
        }
    }
    let learned = evaluate(&agent);
    let random = task
        .random_dataset(2000, 13)
        .reward
        .mean(Kind::Float)
        .double_value(&[]);
    let proprio_only = task
        .reward(&fresh, &(-&fresh.hand))
        .mean(Kind::Float)
        .double_value(&[]);
    let image_only = task
        .reward(&fresh, &fresh.goal)
        .mean(Kind::Float)
        .double_value(&[]);
    println!(
        "before {before:.3} learned {learned:.3} random {random:.3} proprio-only {proprio_only:.3} \
         image-only {image_only:.3} in {:.1}s",
        start.elapsed().as_secs_f64()
    );
    assert!(
        learned > 3.0 * random && learned > random + 0.3,
        "learned {learned:.3} vs random {random:.3}"
    );
    assert!(
        learned > proprio_only.max(image_only),
        "learned {learned:.3} does not beat one-modality policies"
    );
}

//! Every agent trains with every tensor on `learner.run.device`: each agent (MERL, DrQ-v2,
//! DDPG-state, SAC-state, CoRAL with SAC and with latent imagination) is built from its
//! preset on the device the learner would resolve `auto` to on this host (the first CUDA
//! device where there is one, the CPU here), runs one update on a synthetic batch moved
//! there by the agent, and then every parameter, target and optimiser moment must be on
//! that device.

// Test code: panics are the failure reports.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;

use mmrl_learner::agent::Agent;
use mmrl_learner::agents::coral::CoralAgent;
use mmrl_learner::agents::merl::MerlAgent;
use mmrl_learner::agents::sac::SacAgent;
use mmrl_learner::config::{AgentConfig, LearnerConfig, RunConfig};
use mmrl_learner::data::replay_client::BatchSource;
use mmrl_learner::data::sequences::MovingTargetTask;
use mmrl_learner::data::synthetic::{DrawnTargetTask, SequenceSource, SyntheticSource};
use mmrl_learner::device::{DeviceReport, resolve};

fn preset(name: &str) -> LearnerConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(format!("{name}.toml"));
    LearnerConfig::from_file(&path).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn assert_on(agent: &dyn Agent, device: tch::Device, name: &str) {
    let tensors = agent.tensors();
    assert!(tensors.len() > 4, "{name}: {} tensors", tensors.len());
    let moments = tensors.iter().filter(|(n, _)| n.contains("opt")).count();
    assert!(
        moments > 0,
        "{name}: no optimiser state among {:?}",
        tensors.iter().map(|(n, _)| n).collect::<Vec<_>>()
    );
    for (tensor_name, tensor) in &tensors {
        assert_eq!(
            tensor.device(),
            device,
            "{name}: {tensor_name} is on {:?}",
            tensor.device()
        );
    }
}

#[test]
fn every_agent_keeps_every_tensor_on_the_configured_device() {
    tch::set_num_threads(1);
    let device = resolve(&RunConfig::default(), &DeviceReport::probe()).unwrap();
    for name in ["merl-cpu", "drqv2", "ddpg-state", "sac-state"] {
        let mut config = preset(name);
        // Small networks: the test is about placement, not speed.
        match &mut config.agent {
            AgentConfig::Merl(merl) => {
                // The drawn-target task has an image and proprio, no privileged state.
                merl.network
                    .modalities
                    .retain(|m| *m != mmrl_shared::nets::Modality::State);
                if merl.network.modalities.is_empty() {
                    merl.network.modalities = vec![mmrl_shared::nets::Modality::Proprio];
                }
                merl.network.mlp.hidden_dim = 32;
                merl.network.mlp.layers = 2;
                merl.ddpg.batch_size = 8;
            }
            AgentConfig::SacState(sac) => {
                sac.mlp.hidden_dim = 32;
                sac.batch_size = 8;
            }
            AgentConfig::Coral(_) => unreachable!(),
        }
        let task = DrawnTargetTask::default();
        let dims = task.dims();
        let mut source = SyntheticSource::new(task, 64, 8, 1);
        let mut agent: Box<dyn Agent> = match &config.agent {
            AgentConfig::Merl(merl) => Box::new(MerlAgent::new(merl, &dims, device, 1).unwrap()),
            AgentConfig::SacState(sac) => {
                // SAC-state reads proprio + state; the drawn-target task has proprio only.
                let mut sac = sac.clone();
                sac.modalities = vec![mmrl_shared::nets::Modality::Proprio];
                Box::new(SacAgent::new(&sac, &dims, device, 1).unwrap())
            }
            AgentConfig::Coral(_) => unreachable!(),
        };
        let batch = source.next_batch().unwrap();
        agent
            .update(&batch)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_on(agent.as_ref(), device, name);
    }
    for (name, len) in [("coral-cpu", 8), ("coral-imagination-cpu", 8)] {
        let config = preset(name);
        let AgentConfig::Coral(mut coral) = config.agent else {
            panic!("{name} is not CoRAL")
        };
        coral.batch_size = 4;
        coral.sequence_len = len;
        let task = MovingTargetTask::default();
        let mut agent = CoralAgent::new(&coral, &task.dims(), device, 1).unwrap();
        let mut source = SequenceSource::new(task, 32, 16, 4, len as i64, 1);
        let batch = source.next_batch().unwrap();
        agent
            .update(&batch)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_on(&agent, device, name);
    }
}

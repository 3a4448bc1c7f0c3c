//! The CoRAL representation learns: a linear probe from the latent state to the privileged
//! state, after a few hundred representation updates, beats the same probe on the
//! untrained model (same seed, same data) by a clear margin, for V-CoRAL and P-CoRAL
//! (about 17 s of CPU per objective in the test profile).
//!
//! Data: the moving-target task ([`MovingTargetTask`], 16-pixel square): a square of a
//! random colour per episode moves at constant speed and bounces in 64×64 frames; proprio
//! is the agent's hand, which the target ignores. The privileged state (the square's
//! position and velocity) is in no vector input: its position is only in the frames, and
//! its velocity in no single frame, so the RSSM has to carry it across steps (the
//! recurrent path). Both are probed and both must improve.
//!
//! The probe: features `[h_t, mean s_t]` of the posterior filter over whole episodes (no
//! noise, centre crop, from the zero state), the first [`SKIP`] steps of each episode
//! dropped, standardised with the fit set's statistics; ridge regression in closed form on
//! the fit episodes, R² on held-out episodes recorded with another seed. An untrained
//! model's probe is a random-feature regression, so it is the baseline, not zero.
//!
//! Margins: held-out velocity R² higher by at least [`VELOCITY_MARGIN`] and position R² by
//! at least [`POSITION_MARGIN`]. Over seeds 1–6 the smallest gains measured were 0.19
//! (velocity) and 0.27 (position) for V-CoRAL, 0.23 and 0.38 for P-CoRAL
//! (docs/architecture.md, CoRAL section, has every figure). Controls that fail it: the
//! representation's learning rate set to 0 (both gains exactly 0), and training frames
//! shuffled across all steps and episodes (nothing left to learn from the motion: gains of
//! at most 0.05 on either target).
//!
//! `MMRL_PROBE_SEED` (default 1) picks another seed for the data, the networks and the
//! batches; `MMRL_TEST_THREADS` (default 1) sets libtorch's threads.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a failed step is a failed test

use std::time::Instant;

use mmrl_learner::agents::coral::CoralAgent;
use mmrl_learner::config::{CoralConfig, CoralObjective};
use mmrl_learner::data::sequences::{Episodes, MovingTargetTask};
use mmrl_shared::nets::rssm::RssmConfig;
use tch::{Device, Kind, Tensor};

/// Representation updates.
const UPDATES: u64 = 400;
/// Steps at the start of each probe episode left out (the filter needs a few frames to
/// see the motion).
const SKIP: i64 = 5;
/// Ridge penalty on the standardised features.
const RIDGE: f64 = 1.0;
/// Required gain of the held-out velocity R² (mean of x and y) over the untrained model.
const VELOCITY_MARGIN: f64 = 0.1;
/// Required gain of the held-out position R² (mean of x and y) over the untrained model.
const POSITION_MARGIN: f64 = 0.15;

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A CPU-sized CoRAL: the paper's structure and losses (image InfoNCE, proprio
/// reconstruction, reward head, the objective's KL), small widths, 8 sub-sequences of 16
/// steps, Adam (0.9, 0.999) at 1e-3.
fn small(objective: CoralObjective) -> CoralConfig {
    let mut config = CoralConfig {
        objective,
        ..Default::default()
    };
    let n = &mut config.network;
    n.encoder.conv_depth = 4;
    n.encoder.vector_hidden_dim = 32;
    n.encoder.vector_layers = 2;
    n.rssm = RssmConfig {
        deter_dim: 32,
        stoch_dim: 8,
        hidden_dim: 64,
        hidden_layers: 2,
        min_std: 0.1,
    };
    n.actor.hidden_dim = 32;
    n.actor.layers = 2;
    config.sac.critic.hidden_dim = 32;
    config.sac.critic.layers = 2;
    config.contrastive.state_hidden_dim = 64;
    config.heads.proprio_decoder_layers = 2;
    config.heads.proprio_decoder_hidden_dim = 32;
    config.heads.reward_hidden_dim = 32;
    config.model_optim.beta1 = 0.9;
    config.model_optim.beta2 = 0.999;
    config.model_optim.lr = 1e-3;
    config.batch_size = 8;
    config.sequence_len = 16;
    config
}

/// Features `[h_t, mean s_t]` `[E·(T − skip), F]` of whole episodes, the first `skip` steps
/// of each dropped, and the matching privileged state `[E·(T − skip), 4]`.
fn features(agent: &CoralAgent, episodes: &Episodes, skip: i64) -> (Tensor, Tensor) {
    let batch = episodes.episodes(0, episodes.action.size()[0]);
    let (rollout, _) = tch::no_grad(|| agent.rollout(&batch, false, false)).unwrap();
    let steps = batch.len() - skip;
    let x = rollout.features().narrow(1, skip, steps).flatten(0, 1);
    let y = batch
        .state
        .as_ref()
        .unwrap()
        .narrow(1, skip, steps)
        .flatten(0, 1);
    (x, y)
}

/// Ridge regression (features standardised with the fit set's statistics, plus a bias)
/// fit on `(x, y)`; R² of each target column on `(x_test, y_test)`.
fn probe_r2(x: &Tensor, y: &Tensor, x_test: &Tensor, y_test: &Tensor, ridge: f64) -> Vec<f64> {
    let dims = [0i64];
    let mean = x.mean_dim(dims.as_slice(), true, Kind::Float);
    let std = x.std_dim(dims.as_slice(), false, true) + 1e-6;
    let design = |x: &Tensor| {
        let z = ((x - &mean) / &std).to_kind(Kind::Double);
        let bias = Tensor::ones([z.size()[0], 1], (Kind::Double, Device::Cpu));
        Tensor::cat(&[z, bias], 1)
    };
    let a = design(x);
    let gram = a.transpose(0, 1).matmul(&a)
        + Tensor::eye(a.size()[1], (Kind::Double, Device::Cpu)) * ridge;
    let weights = Tensor::linalg_solve(
        &gram,
        &a.transpose(0, 1).matmul(&y.to_kind(Kind::Double)),
        true,
    );
    let y_test = y_test.to_kind(Kind::Double);
    let residual = design(x_test).matmul(&weights) - &y_test;
    let sse = residual
        .square()
        .sum_dim_intlist(dims.as_slice(), false, Kind::Double);
    let sst = (&y_test - y_test.mean_dim(dims.as_slice(), true, Kind::Double))
        .square()
        .sum_dim_intlist(dims.as_slice(), false, Kind::Double);
    Vec::<f64>::try_from(&(-(sse / sst) + 1.0)).unwrap()
}

/// Held-out R² of the probe on `agent`'s features: (position, velocity), each the mean of
/// its x and y columns.
fn probe(agent: &CoralAgent, fit: &Episodes, test: &Episodes) -> (f64, f64) {
    let (x, y) = features(agent, fit, SKIP);
    let (x_test, y_test) = features(agent, test, SKIP);
    let r2 = probe_r2(&x, &y, &x_test, &y_test, RIDGE);
    ((r2[0] + r2[1]) / 2.0, (r2[2] + r2[3]) / 2.0)
}

/// Trains `objective`'s representation for [`UPDATES`] steps and checks the probe margins.
fn representation_learns(objective: CoralObjective) {
    tch::set_num_threads(env_or("MMRL_TEST_THREADS", 1));
    let seed: u64 = env_or("MMRL_PROBE_SEED", 1);
    let task = MovingTargetTask {
        target_size: 16,
        ..Default::default()
    };
    // Training episodes; probe episodes: many short ones, so that the fit and held-out
    // sets each hold hundreds of independent velocities for 40 features.
    let train = task.record(256, 32, 100 + seed);
    let fit = task.record(512, 10, 200 + seed);
    let test = task.record(512, 10, 300 + seed);
    let config = small(objective);
    let start = Instant::now();
    let mut agent = CoralAgent::new(&config, &task.dims(), Device::Cpu, seed).unwrap();
    let (untrained_position, untrained_velocity) = probe(&agent, &fit, &test);
    let (b, l) = (config.batch_size as i64, config.sequence_len as i64);
    let mut last = Vec::new();
    for update in 0..UPDATES {
        tch::manual_seed((seed * 100_000 + update) as i64);
        let (metrics, _) = agent.update_model(&train.sample(b, l)).unwrap();
        last = metrics;
    }
    assert!(
        last.iter().all(|(_, v)| v.is_finite()),
        "{objective:?}: {last:?}"
    );
    let (position, velocity) = probe(&agent, &fit, &test);
    println!(
        "{objective:?} seed {seed}: held-out R² velocity untrained {untrained_velocity:.3} trained {velocity:.3}; \
         position untrained {untrained_position:.3} trained {position:.3} ({UPDATES} updates, {:.1} s; last {last:?})",
        start.elapsed().as_secs_f64()
    );
    assert!(
        velocity >= untrained_velocity + VELOCITY_MARGIN,
        "{objective:?}: velocity R² {velocity:.3} vs untrained {untrained_velocity:.3} (margin {VELOCITY_MARGIN})"
    );
    assert!(
        position >= untrained_position + POSITION_MARGIN,
        "{objective:?}: position R² {position:.3} vs untrained {untrained_position:.3} (margin {POSITION_MARGIN})"
    );
}

#[test]
fn v_coral_latent_state_learns_the_target_position_and_velocity() {
    representation_learns(CoralObjective::Variational);
}

#[test]
fn p_coral_latent_state_learns_the_target_position_and_velocity() {
    representation_learns(CoralObjective::Predictive);
}

/// The probe itself: features that hold the state (plus noise) give R² near 1 held out;
/// features of pure noise give none.
#[test]
fn the_probe_scores_informative_and_random_features() {
    tch::manual_seed(5);
    let options = (Kind::Float, Device::Cpu);
    let state = Tensor::randn([2000, 4], options);
    let state_test = Tensor::randn([2000, 4], options);
    let mixing = Tensor::randn([4, 40], options);
    let informative = |s: &Tensor| s.matmul(&mixing) + Tensor::randn([2000, 40], options) * 0.1;
    let r2 = probe_r2(
        &informative(&state),
        &state,
        &informative(&state_test),
        &state_test,
        RIDGE,
    );
    assert!(r2.iter().all(|&r| r > 0.98), "{r2:?}");
    let noise = Tensor::randn([2000, 40], options);
    let noise_test = Tensor::randn([2000, 40], options);
    let r2 = probe_r2(&noise, &state, &noise_test, &state_test, RIDGE);
    assert!(r2.iter().all(|&r| r.abs() < 0.05), "{r2:?}");
}

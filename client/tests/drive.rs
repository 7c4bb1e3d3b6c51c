//! A policy learnt from a robot's own recording drives: trained inside the
//! test on DART-noised expert frames, a small PilotNet (the `tiny` preset, at
//! 16×32 so that it trains in seconds) passes closed-loop turn and straight
//! scenarios that a policy which never steers fails; and DAgger aggregates
//! frames its learners drove after the expert's own recording.

use parl_client::pipeline::dagger::{DaggerConfig, Learner, record_with_recovery};
use parl_client::pipeline::evaluation;
use parl_client::pipeline::training::{TrainedPolicy, TrainingConfig};
use parl_dat::policy::PolicyConfig;
use parl_sim::dataset::Sample;
use parl_sim::environments;
use parl_sim::frames::{RecordingConfig, record};
use parl_sim::world::Task;

const EPISODES: usize = 6;

fn recording() -> RecordingConfig {
    RecordingConfig {
        height: 16,
        width: 32,
        ..RecordingConfig::default()
    }
}

#[test]
fn a_policy_trained_on_dart_frames_passes_turns_and_straights() -> anyhow::Result<()> {
    let env = environments::by_name("suburb").expect("built-in environment");
    let policy = PolicyConfig::tiny();
    let train: Vec<Sample> = record(&env, 21, 1500, recording())
        .into_iter()
        .map(Sample::from)
        .collect();
    let dir = tempfile::tempdir()?;
    let trained = TrainedPolicy::train(
        &train,
        &policy,
        &TrainingConfig {
            epochs: 15,
            seed: 21,
            ..TrainingConfig::default()
        },
        dir.path(),
        &mut |_, _| {},
    )?;
    let scores = evaluation::closed_loop(trained.net(), &policy, &env, 5, EPISODES);
    let failures = |task: Task| scores.failure_rate[task.as_str()] * EPISODES as f32;
    // A policy that never steers fails every turn (tests/closed_loop.rs in
    // parl-sim); this one, trained for seconds, passes at least 4 of 6.
    assert!(failures(Task::Turn) <= 2.0, "{scores:?}");
    assert!(failures(Task::Straight) <= 1.0, "{scores:?}");
    Ok(())
}

/// `frames` frames of suburb for seed 4 with `dagger`, the tiny learner's
/// checkpoints in `scratch`.
fn suburb_with_dagger(
    frames: usize,
    dagger: &DaggerConfig,
    scratch: &std::path::Path,
    on_iteration: &mut dyn FnMut(usize, usize),
) -> Result<Vec<parl_sim::frames::Frame>, parl_client::pipeline::data::DataError> {
    let env = environments::by_name("suburb").expect("built-in environment");
    record_with_recovery(
        &env,
        4,
        frames,
        recording(),
        dagger,
        Learner {
            policy: &PolicyConfig::tiny(),
            scratch,
        },
        on_iteration,
    )
}

#[test]
fn dagger_aggregates_learner_driven_frames_after_the_experts_own() -> anyhow::Result<()> {
    let dagger = DaggerConfig {
        iterations: 2,
        learner_share: 0.5,
        expert_share: 0.0,
        training: TrainingConfig {
            epochs: 1,
            ..TrainingConfig::default()
        },
    };
    let dir = tempfile::tempdir()?;
    let mut reported = Vec::new();
    let frames = suburb_with_dagger(40, &dagger, dir.path(), &mut |i, n| reported.push((i, n)))?;
    assert_eq!(frames.len(), 40);
    assert_eq!(reported, vec![(1, 30), (2, 40)]);
    let env = environments::by_name("suburb").expect("built-in environment");
    let expert_only = record(&env, 4, 40, recording());
    // The first 20 frames are the expert's own recording, the rest come from
    // other roads, driven by the learners.
    for (a, b) in frames.iter().zip(&expert_only).take(20) {
        assert_eq!(a.rgb, b.rgb);
    }
    assert_ne!(frames[20].rgb, expert_only[20].rgb);
    // The same arguments record the same frames and labels.
    let again = suburb_with_dagger(40, &dagger, &dir.path().join("again"), &mut |_, _| {})?;
    for (f, g) in frames.iter().zip(&again) {
        assert_eq!(f.rgb, g.rgb, "deterministic");
        assert_eq!(f.torque, g.torque, "deterministic");
        assert!((0.0..=1.0).contains(&f.torque));
    }
    let bad = DaggerConfig {
        learner_share: 1.0,
        ..dagger
    };
    let err = suburb_with_dagger(10, &bad, dir.path(), &mut |_, _| {})
        .expect_err("a learner share of 1 leaves no expert frames");
    assert!(err.to_string().contains("learner share"), "{err}");
    Ok(())
}

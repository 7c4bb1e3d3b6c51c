use super::*;
use candle_core::Tensor;
use parl_sim::world::Task;

fn samples(seed: u64, n: usize) -> Vec<Sample> {
    parl_test_support::foreign_datasets::recorded_samples("downtown", seed, n, 16, 32)
}

fn validation_mae(policy: &TrainedPolicy, validation: &[Sample]) -> anyhow::Result<f32> {
    let report = evaluation::offline(policy.net(), &policy.config, validation, 0.1)?;
    Ok(evaluation::balanced_mae(&report))
}

fn training(epochs: usize) -> TrainingConfig {
    TrainingConfig {
        epochs,
        batch_size: 4,
        // Large steps, so that epochs differ and the last is not
        // always the best.
        learning_rate: 3e-2,
        ..TrainingConfig::default()
    }
}

#[test]
fn keeps_the_epoch_best_on_validation() -> anyhow::Result<()> {
    let config = PolicyConfig::tiny();
    let (train, validation) = (samples(1, 24), samples(2, 12));
    let dir = tempfile::tempdir()?;
    let policy = TrainedPolicy::train_selecting(
        &train,
        &validation,
        &config,
        &training(4),
        &dir.path().join("run"),
        &mut |_, _| {},
    )?;
    let selection = policy
        .selection
        .clone()
        .expect("a validation split was given");
    assert_eq!(selection.validation_frames, 12);
    let epochs: Vec<usize> = selection.scores.iter().map(|s| s.epoch).collect();
    assert_eq!(
        epochs,
        [1, 2, 3, 4],
        "no epoch 0 when training from scratch"
    );
    let best = selection.best().expect("four scores");
    assert_eq!(selection.chosen_epoch, best.epoch);
    assert!(
        (validation_mae(&policy, &validation)? - best.balanced_mae).abs() < 1e-6,
        "the returned parameters are the chosen epoch's"
    );

    // Run again on the same checkpoint: everything is resumed, same result.
    let resumed = TrainedPolicy::train_selecting(
        &train,
        &validation,
        &config,
        &training(4),
        &dir.path().join("run"),
        &mut |_, _| {},
    )?;
    assert_eq!(resumed.selection, Some(selection));
    assert_eq!(resumed.safetensors()?, policy.safetensors()?);
    Ok(())
}

#[test]
fn fine_tuning_may_keep_the_initial_parameters() -> anyhow::Result<()> {
    let config = PolicyConfig::tiny();
    let (train, validation) = (samples(1, 24), samples(2, 12));
    let dir = tempfile::tempdir()?;
    let start = TrainedPolicy::train(
        &validation,
        &config,
        &training(3),
        &dir.path().join("start"),
        &mut |_, _| {},
    )?;
    let initial = parameters_of(start.trainer.vars())?;
    let tuned = TrainedPolicy::fine_tune_selecting(
        &train,
        &validation,
        &config,
        &training(2),
        &initial,
        &dir.path().join("tune"),
        &mut |_, _| {},
    )?;
    let selection = tuned
        .selection
        .clone()
        .expect("a validation split was given");
    assert_eq!(selection.scores[0].epoch, 0);
    assert!(
        (selection.scores[0].balanced_mae - validation_mae(&start, &validation)?).abs() < 1e-6,
        "epoch 0 scores the initial parameters"
    );
    assert_eq!(
        selection.chosen_epoch,
        selection.best().expect("scores").epoch
    );
    assert!(
        (validation_mae(&tuned, &validation)? - selection.best().expect("scores").balanced_mae)
            .abs()
            < 1e-6
    );

    let plain = TrainedPolicy::fine_tune(
        &train,
        &config,
        &training(2),
        &initial,
        &dir.path().join("plain"),
        &mut |_, _| {},
    )?;
    assert_eq!(
        plain.selection, None,
        "no validation split, last epoch kept"
    );

    // Every epoch's score is the best of its mixes with the initial
    // parameters: replay each epoch without selection (same seed, same
    // batches) and score the mixes here.
    for epoch in 1..=2 {
        let raw = TrainedPolicy::fine_tune(
            &train,
            &config,
            &training(epoch),
            &initial,
            &dir.path().join(format!("raw-{epoch}")),
            &mut |_, _| {},
        )?;
        let raw = parameters_of(raw.trainer.vars())?;
        let mut best = (f32::INFINITY, 0.0);
        for mix in FINE_TUNE_MIXES {
            let mixed = interpolate(&initial, &raw, mix)?;
            let policy = TrainedPolicy::from_parameters(&config, &mixed, Vec::new())?;
            let mae = validation_mae(&policy, &validation)?;
            if mae < best.0 {
                best = (mae, mix);
            }
        }
        let recorded = selection.scores[epoch];
        assert_eq!(recorded.epoch, epoch);
        assert!(
            (recorded.balanced_mae - best.0).abs() < 1e-6,
            "epoch {epoch}"
        );
        assert_eq!(recorded.mix, best.1, "epoch {epoch}");
    }
    assert!(
        selection.scores.iter().any(|s| s.mix < 1.0),
        "this run's large steps overshoot: some epoch is best mixed back, {:?}",
        selection.scores
    );
    let kept = selection.scores[selection.chosen_epoch];
    assert_eq!(selection.chosen_mix, kept.mix);

    // A finished run resumed from its checkpoint keeps the same candidate.
    let resumed = TrainedPolicy::fine_tune_selecting(
        &train,
        &validation,
        &config,
        &training(2),
        &initial,
        &dir.path().join("tune"),
        &mut |_, _| {},
    )?;
    assert_eq!(resumed.selection, Some(selection));
    assert_eq!(resumed.safetensors()?, tuned.safetensors()?);
    Ok(())
}

#[test]
fn interpolation_is_per_parameter_and_refuses_other_networks() -> anyhow::Result<()> {
    let t = |v: &[f32]| Tensor::new(v, &Device::Cpu);
    let a = ParameterSet::from([("w".to_owned(), t(&[0.0, 2.0])?)]);
    let b = ParameterSet::from([("w".to_owned(), t(&[1.0, 4.0])?)]);
    let at =
        |mix| -> anyhow::Result<Vec<f32>> { Ok(interpolate(&a, &b, mix)?["w"].to_vec1::<f32>()?) };
    assert_eq!(at(1.0)?, [1.0, 4.0]);
    assert_eq!(at(0.0)?, [0.0, 2.0]);
    assert_eq!(at(0.75)?, [0.75, 3.5]);
    let renamed = ParameterSet::from([("v".to_owned(), t(&[1.0, 4.0])?)]);
    assert!(interpolate(&a, &renamed, 0.5).is_err());
    let reshaped = ParameterSet::from([("w".to_owned(), t(&[1.0])?)]);
    assert!(interpolate(&a, &reshaped, 0.5).is_err());
    Ok(())
}

#[test]
fn selection_records_without_mixes_still_load() -> anyhow::Result<()> {
    let old: EpochSelection = serde_json::from_str(
        r#"{"validation_frames": 3, "scores": [{"epoch": 1, "balanced_mae": 0.1}], "chosen_epoch": 1}"#,
    )?;
    assert_eq!(old.chosen_mix, 1.0);
    assert_eq!(old.scores[0].mix, 1.0);
    Ok(())
}

#[test]
fn balancing_repeats_rare_task_types_whole_and_keeps_every_frame() {
    let mut frames = samples(3, 40);
    for (i, s) in frames.iter_mut().enumerate() {
        s.task = Some(match i {
            0..30 => Task::Straight,
            30..38 => Task::Turn,
            _ => Task::Obstacle,
        });
    }
    let balanced = balance_tasks(&frames);
    let count = |task: Task| balanced.iter().filter(|s| s.task == Some(task)).count();
    // An even share is 40 / 3 = 13: turn (8) is repeated once more,
    // obstacle (2) up to the cap of four copies, straight (30) kept once.
    assert_eq!(count(Task::Straight), 30);
    assert_eq!(count(Task::Turn), 8);
    assert_eq!(count(Task::Obstacle), 2 * MAX_TASK_REPEAT);
    for f in &frames {
        assert!(
            balanced.iter().any(|b| std::ptr::eq(*b, f)),
            "every frame is kept"
        );
    }
}

#[test]
fn validation_drives_rank_epochs_before_the_offline_score() -> anyhow::Result<()> {
    let config = PolicyConfig::tiny();
    let (train, validation) = (samples(1, 24), samples(2, 12));
    let dir = tempfile::tempdir()?;
    let drives = ValidationDrives {
        environments: vec!["downtown".into()],
        seed: 9,
        episodes_per_task: 1,
    };
    let policy = TrainedPolicy::train_selecting(
        &train,
        &validation,
        &config,
        &TrainingConfig {
            validation_drives: Some(drives.clone()),
            ..training(3)
        },
        &dir.path().join("run"),
        &mut |_, _| {},
    )?;
    let selection = policy.selection.expect("a validation split was given");
    let failures: Vec<usize> = selection
        .scores
        .iter()
        .map(|s| s.drive_failures.expect("every epoch drives"))
        .collect();
    let chosen = selection.scores[selection.chosen_epoch - 1];
    assert_eq!(chosen.drive_failures, failures.iter().min().copied());
    for s in &selection.scores {
        if s.drive_failures == chosen.drive_failures {
            assert!(
                chosen.balanced_mae <= s.balanced_mae,
                "ties go to the lower MAE"
            );
        }
    }
    // The count is the policy's own: its failed episodes in those drives.
    assert_eq!(
        drives.failures(policy.trainer.net(), &config)?,
        chosen.drive_failures.unwrap_or_default()
    );
    let unknown = ValidationDrives {
        environments: vec!["atlantis".into()],
        ..drives
    };
    assert!(unknown.failures(policy.trainer.net(), &config).is_err());
    Ok(())
}

#[test]
fn a_score_without_drives_has_no_null_in_its_record() -> anyhow::Result<()> {
    let score = ValidationScore {
        epoch: 1,
        balanced_mae: 0.1,
        mix: 1.0,
        drive_failures: None,
    };
    let json = serde_json::to_string(&score)?;
    assert!(
        !json.contains("null") && !json.contains("drive_failures"),
        "{json}"
    );
    let driven = ValidationScore {
        drive_failures: Some(3),
        ..score
    };
    let back: ValidationScore = serde_json::from_str(&serde_json::to_string(&driven)?)?;
    assert_eq!(back, driven);
    Ok(())
}

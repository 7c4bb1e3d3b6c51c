//! Re-runs one robot's FINE_TUNE of a finished `parl demo` from the files it
//! left (the robot's data, the downloaded assisted policy and rehearsal sets,
//! the item's `params_json`), so fine-tuning can be studied without redoing
//! the round. Prints every epoch's validation score and, for the parameters
//! the run keeps, the held-out MAE per task type.
//!
//! ```sh
//! OUT=/tmp/pw-s0; R=robot-downtown
//! sqlite3 $OUT/parl.db "select w.params_json from work_items w join robots r on r.id = w.robot_id \
//!   where w.kind = 4 and r.name = '$R'" > /tmp/params.json
//! cargo run --release -p parl-client --example replay_fine_tune -- \
//!   $OUT/robots/$R $OUT/work/$R/round-1 /tmp/params.json [epochs] [learning_rate] [seed]
//! ```

use std::path::PathBuf;

use anyhow::{Context, Result};
use parl_client::pipeline::evaluation;
use parl_client::pipeline::training::{TrainedPolicy, TrainingConfig};

#[path = "common/fine_tune_inputs.rs"]
mod fine_tune_inputs;

use fine_tune_inputs::FineTuneInputs;

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let usage = "replay_fine_tune DATA_DIR ROUND_DIR PARAMS_JSON [epochs] [learning_rate] [seed]";
    let data_dir = PathBuf::from(args.next().context(usage)?);
    let round_dir = PathBuf::from(args.next().context(usage)?);
    let params_path = PathBuf::from(args.next().context(usage)?);
    let epochs: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(8);
    let learning_rate: f64 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(1e-3);
    // The demo's robot i trains with seed `DemoSettings::robot_seed(i)`
    // (master seed × 1000 + i + 1); give it to replay that run exactly.
    let seed: u64 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(0);

    let FineTuneInputs {
        data,
        model,
        assisted,
        rehearsed,
    } = fine_tune_inputs::load(&data_dir, &round_dir, &params_path)?;
    println!(
        "{}: {} own frames, {} validation, {} rehearsed, {epochs} epochs at lr {learning_rate}",
        data_dir.display(),
        data.train.len(),
        data.validation.len(),
        rehearsed.len()
    );
    let training = TrainingConfig {
        epochs,
        learning_rate,
        seed,
        ..TrainingConfig::default()
    };
    let scratch = tempfile::tempdir()?;
    let tuned = TrainedPolicy::fine_tune_selecting(
        data.train.iter().chain(&rehearsed),
        &data.validation,
        &model.policy,
        &training,
        &assisted,
        &scratch.path().join("tune"),
        &mut |epoch, mse| println!("epoch {epoch}: train mse {mse:.5}"),
    )?;
    if let Some(selection) = &tuned.selection {
        for s in &selection.scores {
            println!(
                "epoch {}: validation balanced MAE {:.4} (mix {})",
                s.epoch, s.balanced_mae, s.mix
            );
        }
        println!(
            "kept epoch {} at mix {}",
            selection.chosen_epoch, selection.chosen_mix
        );
    }
    let report = evaluation::offline(tuned.net(), &model.policy, &data.heldout, 0.1)?;
    for (task, score) in &report.per_task {
        println!("held-out {task}: MAE {:.4}", score.mae);
    }
    println!("held-out overall MAE {:.4}", report.overall.mae);
    Ok(())
}

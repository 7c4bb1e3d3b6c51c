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
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::evaluation;
use parl_client::pipeline::labelling::read_image_set;
use parl_client::pipeline::progress::Progress;
use parl_client::pipeline::rehearsal::{RehearsalParams, samples_of};
use parl_client::pipeline::training::{TrainedPolicy, TrainingConfig};
use parl_dat::checkpoint::validate_safetensors;
use parl_dat::policy::PilotNet;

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

    let mut data = RobotData::load(&data_dir)?;
    data.set_aside_validation();
    let (h, w) = data.train[0].size();
    let model = parl_dat::Config::preset("tiny")?.at_resolution(h as usize, w as usize);
    let progress = Progress::load_or_new(&round_dir, 0)?;
    let done = progress
        .fine_tune
        .context("the robot has not fine-tuned in this round")?;
    let downloads = round_dir.join("downloads");
    let bytes = std::fs::read(downloads.join(format!("{}.safetensors", done.assisted_policy)))?;
    let assisted = validate_safetensors(&PilotNet::tensor_specs(&model.policy)?, &bytes)?;

    let params: serde_json::Value = serde_json::from_slice(&std::fs::read(&params_path)?)?;
    let rehearsal: RehearsalParams = serde_json::from_value(params["rehearsal"].clone())?;
    let mut rehearsed = Vec::new();
    for set in &rehearsal.sets {
        let frames = read_image_set(&downloads.join(format!("{}.parlbndl", set.sha256)))?;
        rehearsed.extend(samples_of(set, frames)?);
    }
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

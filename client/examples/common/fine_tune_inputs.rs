//! What one robot's FINE_TUNE of a finished `parl demo` started from, read
//! back from the files it left, for the examples that re-run it.

use std::path::Path;

use anyhow::{Context, Result};
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::labelling::read_image_set;
use parl_client::pipeline::progress::Progress;
use parl_client::pipeline::rehearsal::{RehearsalParams, samples_of};
use parl_dat::checkpoint::{ParameterSet, validate_safetensors};
use parl_dat::policy::PilotNet;
use parl_sim::dataset::Sample;

/// The robot's data (validation set aside as the robot does), the model
/// geometry, the downloaded assisted policy and the rehearsal samples.
pub struct FineTuneInputs {
    pub data: RobotData,
    pub model: parl_dat::Config,
    pub assisted: ParameterSet,
    pub rehearsed: Vec<Sample>,
}

/// Reads the inputs from the robot's data directory, its round directory
/// and the FINE_TUNE item's `params_json` (saved to `params_path`).
pub fn load(data_dir: &Path, round_dir: &Path, params_path: &Path) -> Result<FineTuneInputs> {
    let mut data = RobotData::load(data_dir)?;
    data.set_aside_validation();
    let (h, w) = data.train.first().context("no training frames")?.size();
    let model = parl_dat::Config::preset("tiny")?.at_resolution(h as usize, w as usize);
    let progress = Progress::load_or_new(round_dir, 0)?;
    let done = progress
        .fine_tune
        .context("the robot has not fine-tuned in this round")?;
    let downloads = round_dir.join("downloads");
    let bytes = std::fs::read(downloads.join(format!("{}.safetensors", done.assisted_policy)))?;
    let assisted = validate_safetensors(&PilotNet::tensor_specs(&model.policy)?, &bytes)?;
    let params: serde_json::Value = serde_json::from_slice(&std::fs::read(params_path)?)?;
    let rehearsal: RehearsalParams = serde_json::from_value(params["rehearsal"].clone())?;
    let mut rehearsed = Vec::new();
    for set in &rehearsal.sets {
        let frames = read_image_set(&downloads.join(format!("{}.parlbndl", set.sha256)))?;
        rehearsed.extend(samples_of(set, frames)?);
    }
    Ok(FineTuneInputs {
        data,
        model,
        assisted,
        rehearsed,
    })
}

//! The robot's small per-round progress file (`<work dir>/round-N/progress.json`):
//! which local steps are done and what they measured, every finished work
//! item's result, and the item in flight. A restarted robot reads it and
//! carries on: local IL and its evaluation are not redone, and an item it
//! held when it stopped is redone (the server accepts that while the lease
//! is still the robot's, and re-offers it after the lease expires).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use parl_proto::v1 as pb;
use serde::{Deserialize, Serialize};

use super::Transfer;
use super::evaluation::{ClosedLoopScores, OfflineReport};
use super::training::EpochSelection;

/// Name of the file inside the round directory.
pub const PROGRESS_FILE: &str = "progress.json";

/// Why the progress file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ProgressError {
    /// Reading or writing failed.
    #[error("progress file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not a progress file of this version.
    #[error("progress file {path}: {source} (delete it to start the round's local steps afresh)")]
    Parse {
        /// The file.
        path: PathBuf,
        /// Why.
        source: serde_json::Error,
    },
}

/// Local IL as trained and evaluated once per round.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalIlDone {
    /// Mean MSE per epoch.
    pub epoch_losses: Vec<f32>,
    /// The epoch kept, chosen on the validation split (`None`: no split).
    #[serde(default)]
    pub selection: Option<EpochSelection>,
    /// On the held-out split.
    pub offline: OfflineReport,
    /// In closed loop (world data only).
    pub closed_loop: Option<ClosedLoopScores>,
}

/// How frames without maps got theirs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SegmentationDone {
    /// Frames with recorded maps the segmenter was trained on.
    pub trained_on: usize,
    /// Frames whose maps it predicted.
    pub segmented: usize,
    /// Cross-entropy per epoch.
    pub epoch_losses: Vec<f32>,
}

/// One generator sub-round this robot trained (a TRAIN_GENERATOR item).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SubRoundDone {
    /// The work item.
    pub work_id: u64,
    /// Its sub-round.
    pub sub_round: u32,
    /// The shared encoder it started from.
    pub encoder_in: String,
    /// The ENCODER_UPDATE it uploaded.
    pub encoder_update: String,
    /// (semantic + instance → frame) pairs trained on.
    pub samples: usize,
    /// Local epochs.
    pub epochs: usize,
    /// Mean |G(s) − x| of the last epoch ([−1, 1] units).
    pub l1: f32,
    /// D's LSGAN loss on real frames, last epoch.
    pub d_real: f32,
    /// D's LSGAN loss on generated frames, last epoch.
    pub d_fake: f32,
    /// G's LSGAN loss, last epoch.
    pub g_gan: f32,
    /// G's feature-matching loss, last epoch.
    pub g_fm: f32,
}

/// One LABEL item answered.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelsDone {
    /// The work item.
    pub work_id: u64,
    /// The GENERATED_IMAGE_SET labelled.
    pub image_set: String,
    /// Labels submitted (one per frame).
    pub frames: usize,
    /// Mean submitted torque.
    pub mean_torque: f32,
    /// Labels the server accepted.
    pub accepted: u32,
}

/// The FINE_TUNE item's result: the PARL policy's scores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FineTuneDone {
    /// The work item.
    pub work_id: u64,
    /// The ASSISTED_POLICY fine-tuned.
    pub assisted_policy: String,
    /// Mean MSE per fine-tuning epoch.
    pub epoch_losses: Vec<f32>,
    /// The epoch kept, chosen on the validation split (`None`: no split).
    #[serde(default)]
    pub selection: Option<EpochSelection>,
    /// Painted frames rehearsed beside the robot's own.
    #[serde(default)]
    pub rehearsal_frames: usize,
    /// The assisted policy before fine-tuning, on the held-out split.
    pub assisted_before_fine_tune: OfflineReport,
    /// The fine-tuned (PARL) policy on the held-out split.
    pub offline: OfflineReport,
    /// The fine-tuned policy in closed loop (world data only).
    pub closed_loop: Option<ClosedLoopScores>,
}

/// A leased item as remembered between runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeldItem {
    /// Work item id.
    pub id: u64,
    /// `WorkKind` value.
    pub kind: i32,
    /// Generator sub-round.
    pub sub_round: u32,
    /// Input artifacts.
    pub inputs: Vec<String>,
    /// Parameters (JSON object).
    pub params_json: String,
}

impl From<&pb::WorkItem> for HeldItem {
    fn from(w: &pb::WorkItem) -> Self {
        Self {
            id: w.id,
            kind: w.kind,
            sub_round: w.sub_round,
            inputs: w.inputs.clone(),
            params_json: w.params_json.clone(),
        }
    }
}

impl HeldItem {
    /// The item as the server sent it (state and lease are not remembered).
    pub fn to_work_item(&self, round_id: u64) -> pb::WorkItem {
        pb::WorkItem {
            id: self.id,
            round_id,
            kind: self.kind,
            sub_round: self.sub_round,
            inputs: self.inputs.clone(),
            params_json: self.params_json.clone(),
            ..Default::default()
        }
    }
}

/// Everything the robot did in one round so far.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// The round.
    pub round_id: u64,
    /// Local IL, once trained and evaluated.
    pub local_il: Option<LocalIlDone>,
    /// Segmentation of frames without maps, once done.
    pub segmentation: Option<SegmentationDone>,
    /// Generator sub-rounds, in the order done.
    pub generator: Vec<SubRoundDone>,
    /// LABEL items answered.
    pub labels: Vec<LabelsDone>,
    /// The FINE_TUNE result.
    pub fine_tune: Option<FineTuneDone>,
    /// Every upload, in order.
    pub uploads: Vec<Transfer>,
    /// Every download, in order (records written before downloads were
    /// kept have none).
    #[serde(default)]
    pub downloads: Vec<Transfer>,
    /// Seconds per stage (summed over items of the same kind).
    pub seconds: BTreeMap<String, f64>,
    /// The item being worked on, if any.
    pub held: Option<HeldItem>,
}

impl Progress {
    /// Reads `dir/progress.json`, or a fresh record for `round_id` when there
    /// is none.
    pub fn load_or_new(dir: &Path, round_id: u64) -> Result<Self, ProgressError> {
        let path = dir.join(PROGRESS_FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => serde_json::from_str(&text).map_err(|source| ProgressError::Parse {
                path: path.clone(),
                source,
            }),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Self {
                round_id,
                ..Self::default()
            }),
            Err(source) => Err(ProgressError::Io { path, source }),
        }
    }

    /// Writes the file atomically (temporary sibling + rename), so a robot
    /// killed mid-write keeps the previous record.
    pub fn save(&self, dir: &Path) -> Result<(), ProgressError> {
        let path = dir.join(PROGRESS_FILE);
        let io = |source| ProgressError::Io {
            path: path.clone(),
            source,
        };
        let json = serde_json::to_vec_pretty(self).map_err(|source| ProgressError::Parse {
            path: path.clone(),
            source,
        })?;
        let tmp = path.with_extension("json.partial");
        std::fs::write(&tmp, json).map_err(io)?;
        std::fs::rename(&tmp, &path).map_err(io)
    }

    /// Adds `seconds` to stage `name`.
    pub fn add_seconds(&mut self, name: &str, seconds: f64) {
        *self.seconds.entry(name.to_owned()).or_default() += seconds;
    }

    /// The last generator sub-round done, if any.
    pub fn last_sub_round(&self) -> Option<&SubRoundDone> {
        self.generator.iter().max_by_key(|s| s.sub_round)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_starts_fresh_without_a_file() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let fresh = Progress::load_or_new(dir.path(), 4)?;
        assert_eq!(fresh.round_id, 4);
        assert!(fresh.local_il.is_none());
        let mut p = fresh;
        p.add_seconds("local_il", 1.5);
        p.add_seconds("local_il", 1.0);
        p.held = Some(HeldItem {
            id: 9,
            kind: pb::WorkKind::Label as i32,
            sub_round: 0,
            inputs: vec!["ab".into()],
            params_json: "{\"frames\":3}".into(),
        });
        p.save(dir.path())?;
        let back = Progress::load_or_new(dir.path(), 4)?;
        assert_eq!(back, p);
        assert_eq!(back.seconds["local_il"], 2.5);
        std::fs::write(dir.path().join(PROGRESS_FILE), "{not json")?;
        assert!(matches!(
            Progress::load_or_new(dir.path(), 4),
            Err(ProgressError::Parse { .. })
        ));
        Ok(())
    }
}

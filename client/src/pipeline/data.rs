//! A robot's dataset as the pipeline uses it: the training split, the
//! held-out split, and the tensors PilotNet trains on.
//!
//! Layout of `--data DIR` (our dataset format, `parl_sim::dataset::ours`):
//! either `DIR/train` + `DIR/heldout` (world data: the held-out set is a
//! balanced evaluation set of the robot's own environment, so situations
//! rare in its own driving are tested as often as common ones, paper
//! Table IV), optionally with `DIR/validation` (a balanced development set
//! drawn like the held-out set from other scenarios, which chooses every
//! policy's kept epoch), or one dataset in `DIR` whose last fifth is held
//! out. Without `DIR/validation`, the validation split is carved from the
//! training frames ([`RobotData::set_aside_validation`]).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::RgbImage;
use image::imageops::FilterType;
use parl_dat::encoding::image_from_rgb8;
use parl_sim::dataset::{Dataset, DatasetError, Sample, ours};

/// Fraction of a single dataset that is held out when no `heldout/` exists.
const HOLDOUT_FRACTION: f64 = 0.2;

/// One block of training frames in this many is set aside as the
/// validation split that picks a training run's best epoch (10 %).
pub const VALIDATION_EVERY: usize = 10;

/// Consecutive frames per block: recorded frames are 0.3 s apart and nearly
/// alike, so single frames set aside would be validated against their own
/// neighbours in training; whole blocks (3 s of driving) are not.
pub const VALIDATION_BLOCK: usize = 10;

/// Why a robot's data cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The dataset could not be read.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The dataset has no steering labels to imitate.
    #[error("{path}: no sample has a steering torque; local IL needs labelled frames")]
    Unlabelled {
        /// The dataset directory.
        path: PathBuf,
    },
    /// Too few samples to split.
    #[error("{path}: {found} labelled samples, need at least {needed} to hold some out")]
    TooSmall {
        /// The dataset directory.
        path: PathBuf,
        /// Labelled samples found.
        found: usize,
        /// Needed.
        needed: usize,
    },
    /// Recording settings out of range.
    #[error("recording settings: {0}")]
    Recording(String),
    /// Tensor conversion failed.
    #[error("building tensors: {0}")]
    Tensor(#[from] parl_dat::Error),
    /// The record of which epoch a training run keeps could not be used.
    #[error("epoch selection record {path}: {reason}")]
    Selection {
        /// The file or directory.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// Tensor conversion failed inside Candle.
    #[error("building tensors: {0}")]
    Candle(#[from] candle_core::Error),
}

/// Training and held-out samples of one robot.
#[derive(Debug, Clone)]
pub struct RobotData {
    /// Where the data came from.
    pub source: PathBuf,
    /// Frames the robot trains on.
    pub train: Vec<Sample>,
    /// Frames it is evaluated on, never trained on.
    pub heldout: Vec<Sample>,
    /// Frames that choose the epoch a policy keeps: `DIR/validation` when
    /// the data has one (a balanced development set, disjoint from
    /// `heldout`), else frames of its own recording set aside from `train`
    /// by [`RobotData::set_aside_validation`] (empty until then). Never
    /// trained on; unlike `heldout`, the robot may look at them while it
    /// trains.
    pub validation: Vec<Sample>,
    /// The built-in world environment the data was recorded in, if every
    /// sample comes from one (closed-loop evaluation is possible then).
    pub world_environment: Option<String>,
}

impl RobotData {
    /// Reads `dir` (see the module docs for the layout).
    pub fn load(dir: &Path) -> Result<Self, DataError> {
        let train_dir = dir.join("train");
        let heldout_dir = dir.join("heldout");
        let validation_dir = dir.join("validation");
        let (train, heldout, validation) = if train_dir.is_dir() && heldout_dir.is_dir() {
            let validation = if validation_dir.is_dir() {
                labelled(ours::read(&validation_dir)?)
            } else {
                Vec::new()
            };
            (
                labelled(ours::read(&train_dir)?),
                labelled(ours::read(&heldout_dir)?),
                validation,
            )
        } else {
            let all = labelled(ours::read(dir)?);
            if all.len() < 5 {
                return Err(DataError::TooSmall {
                    path: dir.to_owned(),
                    found: all.len(),
                    needed: 5,
                });
            }
            let n_out = ((all.len() as f64 * HOLDOUT_FRACTION).round() as usize).max(1);
            let mut train = all;
            let heldout = train.split_off(train.len() - n_out);
            (train, heldout, Vec::new())
        };
        if train.is_empty() || heldout.is_empty() {
            return Err(DataError::Unlabelled {
                path: dir.to_owned(),
            });
        }
        let world_environment = world_environment(train.iter().chain(&heldout));
        Ok(Self {
            source: dir.to_owned(),
            train,
            heldout,
            validation,
            world_environment,
        })
    }

    /// Moves one block of [`VALIDATION_BLOCK`] consecutive training frames
    /// in every [`VALIDATION_EVERY`] (the middle one of each ten, in recording
    /// order) into `validation`. The choice depends only on the frames'
    /// order, so a restarted robot sets aside the same frames. Does nothing
    /// when `validation` is already set (a `DIR/validation` set was loaded,
    /// or this ran before) or the split would hold less than one block.
    pub fn set_aside_validation(&mut self) {
        let period = VALIDATION_EVERY * VALIDATION_BLOCK;
        if !self.validation.is_empty() || self.train.len() < period {
            return;
        }
        let (keep, validation): (Vec<_>, Vec<_>) = std::mem::take(&mut self.train)
            .into_iter()
            .enumerate()
            .partition(|(i, _)| (i / VALIDATION_BLOCK) % VALIDATION_EVERY != VALIDATION_EVERY / 2);
        self.train = keep.into_iter().map(|(_, s)| s).collect();
        self.validation = validation.into_iter().map(|(_, s)| s).collect();
    }

    /// Training samples that carry semantic and instance maps (what the map
    /// bundle is built from). Frames without maps would have to be segmented
    /// first (design, "A round", step 1).
    pub fn train_with_maps(&self) -> impl Iterator<Item = &Sample> {
        self.train
            .iter()
            .filter(|s| s.semantic.is_some() && s.instance.is_some())
    }
}

fn labelled(data: Dataset) -> Vec<Sample> {
    data.iter()
        .filter(|s| s.torque.is_some())
        .cloned()
        .collect()
}

fn world_environment<'a>(mut samples: impl Iterator<Item = &'a Sample>) -> Option<String> {
    let first = samples.next()?.environment.clone();
    let known = parl_sim::environments::by_name(&first).is_some();
    (known && samples.all(|s| s.environment == first)).then_some(first)
}

/// `rgb` at `height`×`width` as a (3, h, w) tensor in [−1, 1] (resized when
/// the data was recorded at another resolution than the policy's).
pub fn frame_tensor(
    rgb: &RgbImage,
    height: usize,
    width: usize,
    device: &Device,
) -> Result<Tensor, DataError> {
    let resized;
    let rgb = if rgb.height() as usize != height || rgb.width() as usize != width {
        resized = image::imageops::resize(rgb, width as u32, height as u32, FilterType::Triangle);
        &resized
    } else {
        rgb
    };
    Ok(image_from_rgb8(rgb.as_raw(), height, width, device)?)
}

/// [frames (n, 3, h, w), torques (n,)] of labelled samples, the batch layout
/// `PolicyTrainer` trains on.
pub fn policy_tensors<'a>(
    samples: impl IntoIterator<Item = &'a Sample>,
    height: usize,
    width: usize,
    device: &Device,
) -> Result<(Tensor, Tensor), DataError> {
    let mut frames = Vec::new();
    let mut torques = Vec::new();
    for s in samples {
        if let Some(t) = s.torque {
            frames.push(frame_tensor(&s.rgb, height, width, device)?);
            torques.push(t);
        }
    }
    let n = torques.len();
    Ok((
        Tensor::stack(&frames, 0)?,
        Tensor::from_vec(torques, n, device)?,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_sim::frames::{RecordingConfig, record};

    fn data(n: usize) -> RobotData {
        let env = parl_sim::environments::by_name("suburb").expect("built-in environment");
        let cfg = RecordingConfig {
            height: 8,
            width: 16,
            ..RecordingConfig::default()
        };
        let mut samples: Vec<Sample> = record(&env, 5, n, cfg)
            .into_iter()
            .map(Sample::from)
            .collect();
        for (i, s) in samples.iter_mut().enumerate() {
            s.name = format!("{i:06}");
        }
        RobotData {
            source: PathBuf::from("test"),
            heldout: samples.split_off(n - 2),
            train: samples,
            validation: Vec::new(),
            world_environment: Some("suburb".into()),
        }
    }

    #[test]
    fn validation_is_one_block_in_ten_never_trained_on() {
        let mut d = data(202);
        d.set_aside_validation();
        let names = |v: &[Sample]| v.iter().map(|s| s.name.clone()).collect::<Vec<_>>();
        let expected: Vec<String> = (50..60)
            .chain(150..160)
            .map(|i| format!("{i:06}"))
            .collect();
        assert_eq!(names(&d.validation), expected);
        assert_eq!(d.train.len(), 180);
        assert!(d.train.iter().all(|s| !expected.contains(&s.name)));
        assert_eq!(d.heldout.len(), 2, "the held-out split is untouched");

        let before = names(&d.train);
        d.set_aside_validation();
        assert_eq!(names(&d.train), before, "set aside once only");
        assert_eq!(d.validation.len(), 20);
    }

    #[test]
    fn too_few_frames_keep_every_frame_for_training() {
        let mut d = data(90);
        d.set_aside_validation();
        assert!(d.validation.is_empty());
        assert_eq!(d.train.len(), 88);
    }

    fn write_split(dir: &Path, env: &str, seed: u64, n: usize) -> anyhow::Result<()> {
        let env = parl_sim::environments::by_name(env).expect("built-in environment");
        let cfg = RecordingConfig {
            height: 8,
            width: 16,
            ..RecordingConfig::default()
        };
        ours::write(dir, &Dataset::from_frames(record(&env, seed, n, cfg)))?;
        Ok(())
    }

    #[test]
    fn a_validation_directory_chooses_epochs_and_keeps_every_training_frame() -> anyhow::Result<()>
    {
        let dir = tempfile::tempdir()?;
        write_split(&dir.path().join("train"), "suburb", 1, 120)?;
        write_split(&dir.path().join("heldout"), "suburb", 2, 6)?;
        write_split(&dir.path().join("validation"), "suburb", 3, 9)?;
        let mut d = RobotData::load(dir.path())?;
        assert_eq!(
            (d.train.len(), d.heldout.len(), d.validation.len()),
            (120, 6, 9)
        );
        d.set_aside_validation();
        assert_eq!(
            (d.train.len(), d.validation.len()),
            (120, 9),
            "the loaded validation set is used, no training frame is set aside"
        );

        std::fs::remove_dir_all(dir.path().join("validation"))?;
        let mut d = RobotData::load(dir.path())?;
        assert!(d.validation.is_empty());
        d.set_aside_validation();
        assert_eq!(
            (d.train.len(), d.validation.len()),
            (110, 10),
            "without one, blocks of the recording are set aside"
        );
        Ok(())
    }
}

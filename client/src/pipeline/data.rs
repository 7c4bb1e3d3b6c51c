//! A robot's dataset as the pipeline uses it: the training split, the
//! held-out split, and the tensors PilotNet trains on.
//!
//! A robot's data is one or more directories, each in a [`DataFormat`]:
//! ours, the Cityscapes layout or AirSim recordings
//! (`parl_sim::dataset`). Real formats are partial: Cityscapes has maps but
//! no steering, AirSim steering but no maps. Frames with a steering torque
//! are what local IL imitates and what the robot is evaluated on; frames
//! with maps but no torque ([`RobotData::maps_only`]) still teach the
//! segmenter and the generator and go into the map bundle. So a robot that
//! recorded AirSim drives and annotated some frames in Cityscapes' layout
//! takes part with both directories; either alone cannot (no maps to learn
//! the generator from; nothing to imitate).
//!
//! Layout of a directory in our format (`parl_sim::dataset::ours`):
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
use parl_sim::dataset::airsim::{self, AirSimOptions};
use parl_sim::dataset::cityscapes::{self, CityscapesOptions};
use parl_sim::dataset::{DatasetError, Sample, ours};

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
    /// `--data` and `--format` do not pair up.
    #[error(
        "{formats} --format values for {dirs} --data directories: give one for all, or one per directory"
    )]
    Formats {
        /// `--data` values.
        dirs: usize,
        /// `--format` values.
        formats: usize,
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

/// How a dataset directory is laid out on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum DataFormat {
    /// Ours (`parl-client sim` writes it): `DIR/train` + `DIR/heldout`
    /// (+ `DIR/validation`), or one dataset whose last fifth is held out.
    #[default]
    Ours,
    /// The Cityscapes layout (`leftImg8bit/` + `gtFine/`), split `train`:
    /// maps, no steering, so nothing to hold out for evaluation.
    Cityscapes,
    /// AirSim recordings (`airsim_rec.txt` + `images/`, one run or a folder
    /// of runs): the last fifth held out. Steering, no maps.
    Airsim,
}

/// One directory of a robot's data.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DataSource {
    /// The directory.
    pub dir: PathBuf,
    /// Its layout.
    pub format: DataFormat,
}

impl DataSource {
    /// A directory in our format.
    pub fn ours(dir: impl Into<PathBuf>) -> Self {
        Self {
            dir: dir.into(),
            format: DataFormat::Ours,
        }
    }

    /// Pairs `--data` directories with `--format` values: none (ours), one
    /// for every directory, or one per directory in order.
    pub fn pair(dirs: &[PathBuf], formats: &[DataFormat]) -> Result<Vec<Self>, DataError> {
        let per_dir = one_for_all_or_each(formats, dirs.len()).ok_or(DataError::Formats {
            dirs: dirs.len(),
            formats: formats.len(),
        })?;
        Ok(dirs
            .iter()
            .zip(per_dir)
            .map(|(dir, format)| Self {
                dir: dir.clone(),
                format: format.copied().unwrap_or_default(),
            })
            .collect())
    }

    /// Its splits, unfiltered; frames resized to `resize` as they are read.
    fn read(&self, resize: Option<(u32, u32)>) -> Result<Splits, DataError> {
        let dir = &self.dir;
        Ok(match self.format {
            DataFormat::Ours => {
                let (train_dir, heldout_dir) = (dir.join("train"), dir.join("heldout"));
                if train_dir.is_dir() && heldout_dir.is_dir() {
                    let validation_dir = dir.join("validation");
                    let validation = if validation_dir.is_dir() {
                        ours::read(&validation_dir)?.samples
                    } else {
                        Vec::new()
                    };
                    Splits {
                        train: ours::read(&train_dir)?.samples,
                        heldout: Some(ours::read(&heldout_dir)?.samples),
                        validation,
                    }
                } else {
                    Splits::train_only(ours::read(dir)?.samples)
                }
            }
            DataFormat::Cityscapes => {
                let options = CityscapesOptions {
                    resize,
                    limit: None,
                };
                Splits::train_only(cityscapes::load(dir, "train", &options)?.samples)
            }
            DataFormat::Airsim => {
                Splits::train_only(airsim::load(dir, &AirSimOptions { resize })?.samples)
            }
        })
    }
}

/// Spreads `values` over `n` items given once for all or once each, in
/// order: each item's value (`None` for every item when none was given), or
/// `None` when the count fits neither.
pub fn one_for_all_or_each<T>(values: &[T], n: usize) -> Option<Vec<Option<&T>>> {
    if values.len() > 1 && values.len() != n {
        return None;
    }
    Some((0..n).map(|i| values.get(i).or(values.first())).collect())
}

/// The splits of one source as read.
struct Splits {
    train: Vec<Sample>,
    /// `None` when the layout has no held-out split.
    heldout: Option<Vec<Sample>>,
    validation: Vec<Sample>,
}

impl Splits {
    fn train_only(train: Vec<Sample>) -> Self {
        Self {
            train,
            heldout: None,
            validation: Vec::new(),
        }
    }
}

/// Training and held-out samples of one robot.
#[derive(Debug, Clone)]
pub struct RobotData {
    /// Where the data came from (the first directory when there are
    /// several).
    pub source: PathBuf,
    /// Frames the robot trains on, each with a steering torque.
    pub train: Vec<Sample>,
    /// Training frames with maps but no steering (e.g. Cityscapes'): the
    /// segmenter and the generator learn from them and they go into the map
    /// bundle; local IL and fine-tuning cannot use them.
    pub maps_only: Vec<Sample>,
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
    /// Reads `dir`, in our format (see the module docs for the layout).
    pub fn load(dir: &Path) -> Result<Self, DataError> {
        Self::load_sources(&[DataSource::ours(dir)], None)
    }

    /// Reads every source into one robot's data: the training frames of
    /// all, the held-out frames of all (a source without a held-out split
    /// gives the last fifth of its steered frames). Frames of the Cityscapes
    /// and AirSim layouts are resized to `resize` as they are read (the
    /// pipeline works at the round's resolution; Cityscapes is 1024×2048).
    pub fn load_sources(
        sources: &[DataSource],
        resize: Option<(u32, u32)>,
    ) -> Result<Self, DataError> {
        let first = sources.first().map(|s| s.dir.clone()).unwrap_or_default();
        let (mut train, mut maps_only, mut heldout, mut validation) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for source in sources {
            let foreign = source.format != DataFormat::Ours;
            let read = source.read(if foreign { resize } else { None })?;
            let (steered, unsteered): (Vec<Sample>, Vec<Sample>) =
                read.train.into_iter().partition(|s| s.torque.is_some());
            maps_only.extend(unsteered.into_iter().filter(|s| s.semantic.is_some()));
            let (source_train, source_heldout) = match read.heldout {
                Some(h) => (steered, labelled(h)),
                None if steered.is_empty() => (steered, Vec::new()),
                None => {
                    if steered.len() < 5 {
                        return Err(DataError::TooSmall {
                            path: source.dir.clone(),
                            found: steered.len(),
                            needed: 5,
                        });
                    }
                    let n_out = ((steered.len() as f64 * HOLDOUT_FRACTION).round() as usize).max(1);
                    let mut train = steered;
                    let heldout = train.split_off(train.len() - n_out);
                    (train, heldout)
                }
            };
            train.extend(source_train);
            heldout.extend(source_heldout);
            validation.extend(labelled(read.validation));
        }
        if train.is_empty() || heldout.is_empty() {
            return Err(DataError::Unlabelled { path: first });
        }
        let world_environment = world_environment(train.iter().chain(&heldout));
        Ok(Self {
            source: first,
            train,
            maps_only,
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

    /// Training samples, steered and maps-only, that carry semantic and
    /// instance maps (what the generator trains on and the map bundle is
    /// built from). Frames without maps would have to be segmented
    /// first (design, "A round", step 1).
    pub fn train_with_maps(&self) -> impl Iterator<Item = &Sample> {
        self.train
            .iter()
            .chain(&self.maps_only)
            .filter(|s| s.semantic.is_some() && s.instance.is_some())
    }
}

fn labelled(samples: Vec<Sample>) -> Vec<Sample> {
    samples.into_iter().filter(|s| s.torque.is_some()).collect()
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
    use parl_sim::dataset::Dataset;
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
            maps_only: Vec::new(),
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

    #[test]
    fn formats_pair_with_directories_once_for_all_or_one_each() {
        use DataFormat::{Airsim, Cityscapes, Ours};
        let dirs = [PathBuf::from("a"), PathBuf::from("b")];
        let formats = |sources: Vec<DataSource>| -> Vec<DataFormat> {
            sources.into_iter().map(|s| s.format).collect()
        };
        assert_eq!(
            formats(DataSource::pair(&dirs, &[]).expect("paired")),
            [Ours, Ours]
        );
        assert_eq!(
            formats(DataSource::pair(&dirs, &[Airsim]).expect("paired")),
            [Airsim, Airsim]
        );
        assert_eq!(
            formats(DataSource::pair(&dirs, &[Airsim, Cityscapes]).expect("paired")),
            [Airsim, Cityscapes]
        );
        let err = DataSource::pair(&dirs, &[Ours, Ours, Airsim]).expect_err("3 for 2");
        assert_eq!(
            err.to_string(),
            "3 --format values for 2 --data directories: give one for all, or one per directory"
        );
    }

    #[test]
    fn airsim_drives_and_cityscapes_annotations_are_one_robots_data() -> anyhow::Result<()> {
        use parl_test_support::foreign_datasets::{
            recorded_samples, write_airsim, write_cityscapes,
        };
        let frames = |seed, n| recorded_samples("downtown", seed, n, 16, 32);
        let dir = tempfile::tempdir()?;
        let (drives, annotated) = (dir.path().join("drives"), dir.path().join("annotated"));
        write_airsim(&drives, &frames(1, 20));
        write_cityscapes(&annotated, "train", "downtown", &frames(2, 6));
        let airsim = DataSource {
            dir: drives.clone(),
            format: DataFormat::Airsim,
        };
        let cityscapes = DataSource {
            dir: annotated.clone(),
            format: DataFormat::Cityscapes,
        };

        let d = RobotData::load_sources(&[airsim.clone(), cityscapes.clone()], Some((8, 16)))?;
        assert_eq!(
            (d.train.len(), d.heldout.len()),
            (16, 4),
            "the last fifth held out"
        );
        assert_eq!(d.maps_only.len(), 6);
        assert_eq!(
            d.train_with_maps().count(),
            6,
            "the drives have no maps yet"
        );
        assert!(
            d.train
                .iter()
                .chain(&d.maps_only)
                .all(|s| s.size() == (8, 16)),
            "foreign frames are read at the round's size"
        );
        assert!(d.maps_only.iter().all(|s| s.torque.is_none()));

        // Alone, the drives are a robot's data without maps (the segmenter
        // then has nothing to learn from: see `segmentation`); the
        // annotations alone have nothing to imitate.
        let d = RobotData::load_sources(std::slice::from_ref(&airsim), None)?;
        assert_eq!((d.train.len(), d.maps_only.len()), (16, 0));
        assert!(d.train.iter().all(|s| s.size() == (16, 32)));
        let err = RobotData::load_sources(std::slice::from_ref(&cityscapes), None)
            .expect_err("nothing to imitate");
        assert!(
            matches!(err, DataError::Unlabelled { ref path } if *path == annotated),
            "{err}"
        );
        // A directory of another layout names what is missing.
        let err = RobotData::load_sources(
            &[DataSource {
                dir: annotated.clone(),
                format: DataFormat::Airsim,
            }],
            None,
        )
        .expect_err("not an AirSim recording");
        assert!(err.to_string().contains("airsim_rec.txt"), "{err}");
        Ok(())
    }
}

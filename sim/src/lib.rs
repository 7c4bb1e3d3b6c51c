//! PARL world (`parl-sim`): a procedural driving world that stands in for the
//! paper's AirSim and Cityscapes experiments, and the loaders that let a user
//! bring their own data instead (design: "Data", "The embedded default").
//!
//! * [`classes`] — the one class table (Cityscapes train ids + lane marking).
//! * [`environments`] — named environments (style + scene statistics).
//! * [`task`] — the task types (turn, obstacle, straight).
//! * [`world`] — roads, vehicles, roadside, ego state, task rule, bicycle model.
//! * [`render`] — ego camera: RGB + semantic + instance in one pass.
//! * [`expert`] — the pure-pursuit expert that labels steering torque.
//! * [`frames`] — frame generation and balanced evaluation sets.
//! * [`closed_loop`] — `Policy` trait and closed-loop failure rates.
//! * [`dataset`] — in-memory dataset and the on-disk formats.
//! * [`maps`] — instance edges (Pix2PixHD input), class and instance statistics.
//! * [`preview`] — palette images and the preview grid.
//!
//! A robot's own data, written in our format and read back:
//!
//! ```
//! use parl_sim::dataset::{Dataset, ours};
//! use parl_sim::frames::{RecordingConfig, record};
//!
//! let env = parl_sim::environments::by_name("suburb").expect("built-in");
//! let cfg = RecordingConfig { height: 16, width: 32, ..RecordingConfig::default() };
//! let data = Dataset::from_frames(record(&env, 7, 3, cfg));
//! let dir = tempfile::tempdir()?;
//! ours::write(dir.path(), &data)?;
//! let back = ours::read(dir.path())?;
//! assert_eq!(back.len(), 3);
//! assert!(back.iter().all(|s| s.torque.is_some() && s.semantic.is_some()));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod classes;
pub mod closed_loop;
pub mod dataset;
pub mod environments;
pub mod expert;
pub mod frames;
pub mod maps;
pub mod preview;
pub mod render;
pub mod task;
pub mod world;

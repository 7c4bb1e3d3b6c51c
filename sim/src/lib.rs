//! PARL world (`parl-sim`): a procedural driving world that stands in for the
//! paper's AirSim and Cityscapes experiments, and the loaders that let a user
//! bring their own data instead (design: "Data", "The embedded default").
//!
//! * [`classes`] — the one class table (Cityscapes train ids + lane marking).
//! * [`environments`] — named environments (style + scene statistics).
//! * [`world`] — roads, vehicles, roadside, ego state, task rule, bicycle model.
//! * [`render`] — ego camera: RGB + semantic + instance in one pass.
//! * [`expert`] — the pure-pursuit expert that labels steering torque.
//! * [`frames`] — frame generation and balanced evaluation sets.
//! * [`closed_loop`] — `Policy` trait and closed-loop failure rates.
//! * [`dataset`] — in-memory dataset and the on-disk formats.
//! * [`maps`] — instance edges (Pix2PixHD input), class and instance statistics.
//! * [`preview`] — palette images and the preview grid.

pub mod classes;
pub mod closed_loop;
pub mod dataset;
pub mod environments;
pub mod expert;
pub mod frames;
pub mod maps;
pub mod preview;
pub mod render;
pub mod world;

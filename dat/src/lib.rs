//! PARL's DAT network and steering policy, all in Candle (paper §III-B, equations 1–5).
//!
//! Model code takes its weights through a `VarBuilder` and never touches files, the
//! network or the CLI; every convolution, padding, norm and pool goes through [`ops`].
//! Images are f32 (b, 3, h, w) in [−1, 1]; semantic maps are row-major `u8` class ids
//! (255 = ignore), instance maps row-major ids of any integer type.

pub mod ops;

pub mod allocator;
pub mod augment;
pub mod checkpoint;
pub mod class_colours;
pub mod config;
pub mod discriminator;
pub mod encoding;
pub mod error;
pub mod fedavg;
pub mod generator;
pub mod init;
pub mod losses;
pub mod nn;
pub mod optim;
pub mod policy;
pub mod segmenter;
pub mod spatial;
pub mod train;
pub mod where_what;

#[cfg(any(test, feature = "testing"))]
pub mod testing;

pub use config::{Config, ParameterSetKind};
pub use error::{Error, Result};

//! The one error type of `parl-dat` for everything that is not a plain Candle failure inside a
//! model: bad maps, mismatched parameter files, FedAvg inputs, configs.

use std::path::PathBuf;

/// Errors of this crate. Shape and name mismatches name the tensor and both shapes so that a
/// wrong model file is diagnosable from the message alone.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    #[error("{what}: expected {expected} values for a {height}x{width} map, got {got}")]
    MapSize {
        what: &'static str,
        height: usize,
        width: usize,
        expected: usize,
        got: usize,
    },

    #[error(
        "semantic map pixel {index} has class {class}, but the model has {num_classes} classes (255 = ignore)"
    )]
    ClassOutOfRange {
        index: usize,
        class: u8,
        num_classes: usize,
    },

    #[error("tensor `{name}` is missing from {source_name}")]
    MissingTensor { name: String, source_name: String },

    #[error("tensor `{name}` in {source_name} is not a parameter of this model")]
    UnexpectedTensor { name: String, source_name: String },

    #[error("tensor `{name}` in {source_name} has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        name: String,
        source_name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    #[error("model file {path}: {reason}")]
    ModelFile { path: PathBuf, reason: String },

    #[error("FedAvg: {0}")]
    FedAvg(String),

    #[error("invalid config: {0}")]
    Config(String),

    #[error("invalid input: {0}")]
    Input(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

//! QUALITY_SCORES: the quality filter's verdict on every painted image (design
//! step 6), as the paint step stores it and the strategy reads it back to
//! hand out LABEL and FINE_TUNE work.

use serde::{Deserialize, Serialize};

/// The QUALITY_SCORES artifact (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityScores {
    /// Layout version, 1.
    pub version: u32,
    /// The round.
    pub round: i64,
    /// The AUGMENTED_MAP_SET painted; frame m of every style is its map m.
    pub map_set: String,
    /// The shared encoder E_final every style was painted with.
    pub encoder: String,
    /// `filter_threshold`: a frame passes when its score is at least this.
    pub threshold: f32,
    /// One entry per robot style, by robot id.
    pub styles: Vec<StyleScores>,
}

/// The verdicts on one robot's style.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StyleScores {
    /// The robot whose H_j and D_j painted and scored.
    pub style_robot: i64,
    /// Its STYLE_HEAD.
    pub head: String,
    /// Its DISCRIMINATOR.
    pub discriminator: String,
    /// The image sets holding the painted maps, in map order.
    pub image_sets: Vec<ImageSetRef>,
    /// D_j's score of each painted map (mean patch output over scales,
    /// clamped to [0, 1]), by map index.
    pub scores: Vec<f32>,
    /// Whether each map's painting passed the filter, by map index.
    pub passed: Vec<bool>,
    /// Fraction passed.
    pub pass_rate: f32,
}

/// One GENERATED_IMAGE_SET: maps `first_map .. first_map + frames`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSetRef {
    /// Its SHA-256.
    pub sha256: String,
    /// The augmented map its frame 0 shows.
    pub first_map: u32,
    /// Its frame count.
    pub frames: u32,
}

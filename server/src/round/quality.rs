//! QUALITY_SCORES: the quality filter's verdict on every painted image (design
//! step 6), as the paint step stores it and the strategy reads it back to
//! hand out LABEL and FINE_TUNE work.

use serde::{Deserialize, Serialize};

/// The QUALITY_SCORES artifact (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityScores {
    /// Layout version, 2 (1 had no per-style judge and threshold).
    pub version: u32,
    /// The round.
    pub round: i64,
    /// The AUGMENTED_MAP_SET painted; frame m of every style is its map m.
    pub map_set: String,
    /// The shared encoder E_final every style was painted with.
    pub encoder: String,
    /// `filter_threshold`: what D_j's scores are held to, for a style
    /// judged by its discriminator.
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
    /// What judged the paintings.
    pub judge: StyleJudge,
    /// A painting passed when its score was at least this.
    pub threshold: f32,
    /// The judge's score of each painted map, by map index: D_j's mean
    /// patch output over scales, or the share of pixels in the robot's class
    /// colours; both in [0, 1].
    pub scores: Vec<f32>,
    /// Whether each map's painting passed the filter, by map index.
    pub passed: Vec<bool>,
    /// Fraction passed.
    pub pass_rate: f32,
}

/// What judges a style's paintings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StyleJudge {
    /// D_j's score against the round's `filter_threshold` (the paper's
    /// filter), for a robot that uploaded no quality filter.
    Discriminator,
    /// The robot's class colours against the threshold it calibrated on its
    /// own paintings (the robot's `style_filter`; docs/quality.md).
    ClassColours,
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

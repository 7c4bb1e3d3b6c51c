//! Content validation per artifact kind, fed chunk by chunk as an upload
//! arrives, so a bad artifact is refused without ever being held whole.

pub mod json;
mod maps;
mod model_specs;
mod safetensors;

use parl_proto::Bytes;
use std::collections::BTreeMap;

use parl_proto::v1::ArtifactKind;
use serde::Deserialize;

pub use maps::{ClassIds, MAX_FRAME_PIXELS};
pub use safetensors::TensorSpec;

/// Why uploaded content is not a valid artifact of its kind.
#[derive(Debug, Clone, thiserror::Error, PartialEq, Eq)]
pub enum ValidationError {
    /// Not a parseable safetensors file.
    #[error("safetensors: {0}")]
    Safetensors(String),
    /// A tensor the kind requires is missing or has the wrong shape.
    #[error("safetensors: tensor {name}: {problem}")]
    Tensor {
        /// Tensor name.
        name: String,
        /// What is wrong.
        problem: String,
    },
    /// Not a well-formed bundle.
    #[error("bundle: {0}")]
    Bundle(#[from] parl_proto::bundle::BundleError),
    /// A PNG member is wrong.
    #[error("bundle frame {frame} ({layer}): {problem}")]
    Map {
        /// Frame index.
        frame: usize,
        /// Layer name.
        layer: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// Not the JSON the kind needs.
    #[error("json: {0}")]
    Json(String),
    /// The blocking task that validated a piece failed (a bug).
    #[error("validator task: {0}")]
    Task(String),
}

/// Required tensors per safetensors artifact kind: kind → tensor name → shape.
///
/// The shapes depend on the model preset, which `parl-dat` owns; the server
/// only holds the value. Build it with [`ModelSpecs::insert`] (e.g. from
/// `parl-dat`'s `VarMap` of a preset) and put it in `Config::model_specs`.
/// Kinds without an entry get the structural check only.
///
/// A round's specs also carry its frame size, which its map bundles must
/// have ([`ModelSpecs::for_model`]); configured specs (outside a round) do
/// not.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(from = "BTreeMap<String, BTreeMap<String, Vec<u64>>>")]
pub struct ModelSpecs {
    by_kind: BTreeMap<String, BTreeMap<String, Vec<u64>>>,
    frame_size: Option<(u32, u32)>,
}

impl From<BTreeMap<String, BTreeMap<String, Vec<u64>>>> for ModelSpecs {
    fn from(by_kind: BTreeMap<String, BTreeMap<String, Vec<u64>>>) -> Self {
        Self {
            by_kind,
            frame_size: None,
        }
    }
}

impl ModelSpecs {
    /// (height, width) of the frames of a round's map bundles; `None`
    /// outside a round.
    pub fn frame_size(&self) -> Option<(u32, u32)> {
        self.frame_size
    }

    /// Requires `name` with `shape` in artifacts of `kind`.
    pub fn insert(&mut self, kind: ArtifactKind, name: impl Into<String>, shape: Vec<u64>) {
        self.by_kind
            .entry(kind_key(kind))
            .or_default()
            .insert(name.into(), shape);
    }

    /// The tensors `kind` requires, if any are configured.
    pub fn for_kind(&self, kind: ArtifactKind) -> Option<&BTreeMap<String, Vec<u64>>> {
        self.by_kind.get(&kind_key(kind))
    }
}

/// Config key of a kind: its proto name without prefix, lowercase
/// (`ARTIFACT_KIND_STYLE_HEAD` → `style_head`).
pub fn kind_key(kind: ArtifactKind) -> String {
    kind.as_str_name()
        .trim_start_matches("ARTIFACT_KIND_")
        .to_ascii_lowercase()
}

/// How content of a kind is checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A safetensors file.
    Safetensors,
    /// A bundle of semantic + instance maps.
    MapBundle,
    /// A bundle of RGB images.
    ImageBundle,
    /// A JSON object.
    JsonObject,
    /// JSON metrics: an object whose leaves are numbers, strings or booleans.
    Metrics,
    /// Dataset statistics: a JSON object whose `style_filter`, if any, is a
    /// quality filter that can be used as it stands.
    DatasetStats,
}

/// The format of each kind; `None` for UNSPECIFIED.
pub fn format_of(kind: ArtifactKind) -> Option<Format> {
    use ArtifactKind as K;
    Some(match kind {
        K::Unspecified => return None,
        K::SharedEncoder
        | K::EncoderUpdate
        | K::StyleHead
        | K::Discriminator
        | K::AssistedPolicy
        | K::LocalPolicy
        | K::WhereWhat => Format::Safetensors,
        K::MapBundle | K::AugmentedMapSet => Format::MapBundle,
        K::GeneratedImageSet => Format::ImageBundle,
        K::DatasetStats => Format::DatasetStats,
        K::LabelSet | K::QualityScores => Format::JsonObject,
        K::Metrics => Format::Metrics,
    })
}

/// What a validator needs to know beyond the bytes.
#[derive(Debug, Clone, Copy)]
pub struct Rules<'a> {
    /// Required tensors, for safetensors kinds; the round's frame size, for
    /// map bundles.
    pub specs: &'a ModelSpecs,
    /// Valid semantic class ids, for map bundles.
    pub class_ids: &'a ClassIds,
    /// Frames a bundle may index.
    pub max_bundle_frames: usize,
}

/// A streaming validator for one artifact.
#[derive(Debug)]
pub enum ContentValidator {
    /// Safetensors header parse, then byte counting.
    Safetensors(safetensors::SafetensorsValidator),
    /// PNG members decoded one at a time.
    Bundle(maps::BundleValidator),
    /// JSON, buffered (its kinds are capped small).
    Json(json::JsonValidator),
}

impl ContentValidator {
    /// A validator for `kind` declared `total_size` bytes long.
    pub fn new(kind: ArtifactKind, total_size: u64, rules: Rules<'_>) -> Option<Self> {
        Some(match format_of(kind)? {
            Format::Safetensors => Self::Safetensors(safetensors::SafetensorsValidator::new(
                total_size,
                rules.specs.for_kind(kind).cloned().unwrap_or_default(),
            )),
            Format::MapBundle => Self::Bundle(maps::BundleValidator::maps(
                rules.class_ids.clone(),
                maps::BundleLimits {
                    max_frames: rules.max_bundle_frames,
                    frame_size: rules.specs.frame_size(),
                },
            )),
            // Image sets are the cloud's (or an operator's): the frame limit
            // only.
            Format::ImageBundle => {
                Self::Bundle(maps::BundleValidator::images(maps::BundleLimits {
                    max_frames: rules.max_bundle_frames,
                    frame_size: None,
                }))
            }
            Format::JsonObject => Self::Json(json::JsonValidator::new(json::JsonCheck::Object)),
            Format::Metrics => Self::Json(json::JsonValidator::new(json::JsonCheck::Metrics)),
            Format::DatasetStats => {
                Self::Json(json::JsonValidator::new(json::JsonCheck::DatasetStats))
            }
        })
    }

    /// Checks the next bytes.
    pub fn feed(&mut self, bytes: &[u8]) -> Result<(), ValidationError> {
        match self {
            Self::Safetensors(v) => v.feed(bytes),
            Self::Bundle(v) => v.feed(bytes),
            Self::Json(v) => {
                v.feed(bytes);
                Ok(())
            }
        }
    }

    /// [`Self::feed`] on a blocking thread when the content's members are
    /// images (a bundle's PNGs are decoded as they complete): that work then
    /// never holds up the async workers that serve every other call. Other
    /// formats are fed in place (header parsing, counting, buffering).
    pub async fn feed_chunk(&mut self, chunk: &Bytes) -> Result<(), ValidationError> {
        if !matches!(self, Self::Bundle(_)) {
            return self.feed(chunk);
        }
        // Moved to the thread and back; an empty JSON buffer stands in meanwhile.
        let mut owned = std::mem::replace(
            self,
            Self::Json(json::JsonValidator::new(json::JsonCheck::Object)),
        );
        let chunk = chunk.clone();
        let (owned, result) = tokio::task::spawn_blocking(move || {
            let result = owned.feed(&chunk);
            (owned, result)
        })
        .await
        .map_err(|e| ValidationError::Task(e.to_string()))?;
        *self = owned;
        result
    }

    /// Checks the content is complete and valid.
    pub fn finish(self) -> Result<(), ValidationError> {
        match self {
            Self::Safetensors(v) => v.finish(),
            Self::Bundle(v) => v.finish(),
            Self::Json(v) => v.finish(),
        }
    }
}

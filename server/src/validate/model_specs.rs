//! The tensors each safetensors kind must hold in a round, derived from the round's model
//! preset and resolution.
//!
//! `parl-dat` owns the networks, so the expected names and shapes come from instantiating
//! its presets, never from a copy kept here: a robot's upload is checked against exactly
//! what the cloud will load it into.

use parl_dat::{Config as ModelConfig, ParameterSetKind};
use parl_proto::v1::ArtifactKind;

use super::ModelSpecs;

/// Which parameter set each safetensors artifact kind holds.
const PARAMETER_SETS: [(ArtifactKind, ParameterSetKind); 7] = [
    (ArtifactKind::SharedEncoder, ParameterSetKind::Encoder),
    (ArtifactKind::EncoderUpdate, ParameterSetKind::Encoder),
    (ArtifactKind::StyleHead, ParameterSetKind::StyleHead),
    (ArtifactKind::Discriminator, ParameterSetKind::Discriminator),
    (ArtifactKind::LocalPolicy, ParameterSetKind::Policy),
    (ArtifactKind::AssistedPolicy, ParameterSetKind::Policy),
    (ArtifactKind::WhereWhat, ParameterSetKind::WhereWhat),
];

impl ModelSpecs {
    /// The specs of every model kind for a preset (`tiny`, `two_core`, `paper`) with a
    /// policy preset (`pilotnet`, `tiny`; empty: the preset's own) at `height`×`width`; an
    /// unknown preset or a resolution the networks cannot take is an error message for the
    /// operator.
    ///
    /// Builds each network once (allocating its weights), so callers cache the result.
    pub fn for_model(
        preset: &str,
        policy_preset: &str,
        height: u32,
        width: u32,
    ) -> Result<Self, String> {
        let model = ModelConfig::for_round(preset, policy_preset, height as usize, width as usize)
            .map_err(|e| e.to_string())?;
        let mut specs = Self {
            frame_size: Some((height, width)),
            ..Self::default()
        };
        for (kind, set) in PARAMETER_SETS {
            let tensors = model.tensor_specs(set).map_err(|e| e.to_string())?;
            for (name, shape) in tensors {
                specs.insert(kind, name, shape.into_iter().map(|d| d as u64).collect());
            }
        }
        Ok(specs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_follow_the_preset_and_resolution() {
        let small = ModelSpecs::for_model("tiny", "", 16, 32).expect("tiny preset");
        let large = ModelSpecs::for_model("tiny", "", 32, 64).expect("tiny preset");
        let head = small.for_kind(ArtifactKind::StyleHead).expect("head specs");
        assert!(!head.is_empty());
        assert_eq!(
            small.for_kind(ArtifactKind::SharedEncoder),
            small.for_kind(ArtifactKind::EncoderUpdate)
        );
        assert_ne!(
            small.for_kind(ArtifactKind::LocalPolicy),
            large.for_kind(ArtifactKind::LocalPolicy),
            "the policy's fully connected input follows the resolution"
        );
        assert!(ModelSpecs::for_model("huge", "", 16, 32).is_err());
        assert!(ModelSpecs::for_model("tiny", "huge", 16, 32).is_err());
        let pilotnet = ModelSpecs::for_model("tiny", "pilotnet", 64, 128).expect("PilotNet");
        let tiny = ModelSpecs::for_model("tiny", "", 64, 128).expect("tiny preset");
        let policy = |s: &ModelSpecs| s.for_kind(ArtifactKind::LocalPolicy).cloned();
        assert_ne!(
            policy(&pilotnet),
            policy(&tiny),
            "the policy preset picks the policy"
        );
        assert_eq!(
            pilotnet.for_kind(ArtifactKind::StyleHead),
            tiny.for_kind(ArtifactKind::StyleHead),
            "and nothing else"
        );
    }
}

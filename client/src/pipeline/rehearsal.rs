//! Rehearsal during fine-tuning (design, "A round", step 9): the labelled
//! augmented images the assisted policy learnt from, painted in the robot's
//! own style, mixed into the robot's own frames while it fine-tunes.
//!
//! Why: a robot whose own data lacks a situation (suburb has no obstacle
//! frame) forgets what the assisted policy learnt about it when it
//! fine-tunes on its own frames alone. Measured on the default demo (seed
//! 0): suburb's assisted policy before fine-tuning had obstacle MAE 0.059,
//! after five epochs on suburb's own frames 0.128 — worse than local IL's
//! 0.077. Rehearsing the labelled set keeps the peers' situations in every
//! mini-batch while the robot's own frames sharpen its own.
//!
//! The FINE_TUNE item names the image sets (inputs, so the robot may read
//! them) and carries their labels in `params_json.rehearsal` (docs/round.md):
//!
//! ```json
//! {"sets": [{"sha256": "<GENERATED_IMAGE_SET>", "labels": [0.47, null, …]}]}
//! ```
//!
//! `labels[f]` is frame f's map label, `null` where the map kept no label or
//! its painting failed the quality filter (such a frame is not rehearsed);
//! `tasks[f]` (optional) is the task type of the map's source frame, so that
//! task balancing counts a peer's stopped car as an obstacle frame.

use image::RgbImage;
use parl_sim::dataset::Sample;
use parl_sim::world::Task;
use serde::Deserialize;

/// `params_json.rehearsal` of a FINE_TUNE item.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RehearsalParams {
    /// The image sets, each with one label slot per frame.
    pub sets: Vec<RehearsalSet>,
}

/// One GENERATED_IMAGE_SET to rehearse and its frames' labels.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RehearsalSet {
    /// The set's SHA-256 (an input of the item).
    pub sha256: String,
    /// Per frame: the aggregated label, or `null` (not rehearsed).
    pub labels: Vec<Option<f32>>,
    /// Per frame: the task type of the map's source frame, when the cloud
    /// knows it; empty when it knows none. A name this robot does not know is
    /// taken as unknown: the frame is still rehearsed.
    #[serde(default)]
    pub tasks: Vec<Option<String>>,
}

/// Why a rehearsal set cannot be used.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RehearsalError {
    /// The set and its labels do not line up.
    #[error("image set {sha256}: {frames} frames but {labels} label slots")]
    Length {
        /// The set.
        sha256: String,
        /// Frames in the downloaded set.
        frames: usize,
        /// Label slots in the params.
        labels: usize,
    },
    /// The set and its task slots do not line up.
    #[error("image set {sha256}: {frames} frames but {tasks} task slots")]
    Tasks {
        /// The set.
        sha256: String,
        /// Frames in the downloaded set.
        frames: usize,
        /// Task slots in the params.
        tasks: usize,
    },
    /// A label outside the torque range.
    #[error("image set {sha256}, frame {frame}: label {label} is outside [0, 1]")]
    Label {
        /// The set.
        sha256: String,
        /// The frame.
        frame: usize,
        /// The label.
        label: f32,
    },
}

/// The environment name rehearsal samples carry (never a world
/// environment: they are painted, not recorded).
pub const REHEARSAL_ENVIRONMENT: &str = "rehearsal";

/// The labelled frames of one downloaded set as training samples (frames
/// with a `null` label are skipped). A length mismatch or a label outside
/// [0, 1] is an error naming the set: a bad item, never a guessed label.
pub fn samples_of(
    set: &RehearsalSet,
    frames: Vec<RgbImage>,
) -> Result<Vec<Sample>, RehearsalError> {
    if frames.len() != set.labels.len() {
        return Err(RehearsalError::Length {
            sha256: set.sha256.clone(),
            frames: frames.len(),
            labels: set.labels.len(),
        });
    }
    if !set.tasks.is_empty() && set.tasks.len() != frames.len() {
        return Err(RehearsalError::Tasks {
            sha256: set.sha256.clone(),
            frames: frames.len(),
            tasks: set.tasks.len(),
        });
    }
    let mut out = Vec::new();
    for (frame, (rgb, label)) in frames.into_iter().zip(&set.labels).enumerate() {
        let Some(label) = *label else { continue };
        let task = set
            .tasks
            .get(frame)
            .and_then(Option::as_deref)
            .and_then(|t| t.parse::<Task>().ok());
        if !(0.0..=1.0).contains(&label) {
            return Err(RehearsalError::Label {
                sha256: set.sha256.clone(),
                frame,
                label,
            });
        }
        out.push(Sample {
            name: format!("{}@{frame}", &set.sha256[..16.min(set.sha256.len())]),
            rgb,
            semantic: None,
            instance: None,
            torque: Some(label),
            task,
            environment: REHEARSAL_ENVIRONMENT.to_owned(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frames(n: usize) -> Vec<RgbImage> {
        (0..n)
            .map(|i| RgbImage::from_pixel(8, 4, image::Rgb([i as u8, 0, 0])))
            .collect()
    }

    #[test]
    fn labelled_frames_become_samples_and_null_ones_are_skipped() {
        let set = RehearsalSet {
            sha256: "ab".repeat(32),
            labels: vec![Some(0.4), None, Some(0.6)],
            tasks: Vec::new(),
        };
        let samples = samples_of(&set, frames(3)).expect("ok");
        assert_eq!(samples.len(), 2);
        assert_eq!(samples[0].torque, Some(0.4));
        assert_eq!(samples[1].torque, Some(0.6));
        // Frame 2's pixels, so the skipped frame did not shift the pairing.
        assert_eq!(samples[1].rgb.get_pixel(0, 0).0[0], 2);
        assert_eq!(samples[1].environment, REHEARSAL_ENVIRONMENT);
        assert_eq!(samples[0].task, None);
    }

    #[test]
    fn rehearsed_frames_take_their_maps_task_and_unknown_names_stay_unknown() {
        let set = RehearsalSet {
            sha256: "ef".repeat(32),
            labels: vec![Some(0.9), Some(0.5), Some(0.5)],
            tasks: vec![Some("obstacle".into()), None, Some("roundabout".into())],
        };
        let samples = samples_of(&set, frames(3)).expect("ok");
        let tasks: Vec<Option<Task>> = samples.iter().map(|s| s.task).collect();
        assert_eq!(tasks, vec![Some(Task::Obstacle), None, None]);
        let short = RehearsalSet {
            tasks: vec![None],
            ..set
        };
        assert!(matches!(
            samples_of(&short, frames(3)),
            Err(RehearsalError::Tasks {
                frames: 3,
                tasks: 1,
                ..
            })
        ));
    }

    #[test]
    fn mismatched_lengths_and_out_of_range_labels_are_refused() {
        let set = RehearsalSet {
            sha256: "cd".repeat(32),
            labels: vec![Some(0.5); 2],
            tasks: Vec::new(),
        };
        assert!(matches!(
            samples_of(&set, frames(3)),
            Err(RehearsalError::Length {
                frames: 3,
                labels: 2,
                ..
            })
        ));
        let bad = RehearsalSet {
            sha256: "cd".repeat(32),
            labels: vec![Some(0.5), Some(1.5)],
            tasks: Vec::new(),
        };
        assert!(matches!(
            samples_of(&bad, frames(2)),
            Err(RehearsalError::Label { frame: 1, .. })
        ));
    }

    #[test]
    fn params_parse_and_refuse_unknown_fields() {
        let p: RehearsalParams =
            serde_json::from_str(r#"{"sets": [{"sha256": "x", "labels": [0.5, null]}]}"#)
                .expect("ok");
        assert_eq!(p.sets[0].labels, vec![Some(0.5), None]);
        assert!(serde_json::from_str::<RehearsalParams>(r#"{"sets": [], "extra": 1}"#).is_err());
    }
}

//! The FINE_TUNE items (design step 9) with their rehearsal sets: each
//! robot gets the assisted policy and, to mix into its own frames while it
//! fine-tunes, the labelled augmented maps painted in its own style — the
//! images it labelled, now with the aggregated labels, of the maps that came
//! from its peers (docs/round.md, `FINE_TUNE`).
//!
//! Why: a robot whose data lacks a situation forgets what the assisted
//! policy learnt about it when it fine-tunes on its own frames alone
//! (measured: suburb, no obstacle frame of its own, went from obstacle MAE
//! 0.059 before fine-tuning to 0.128 after). The images are the robot's own
//! style, where its discriminator passed them, so rehearsal adds no style it
//! has never seen and no frame of another robot.

use serde::Serialize;

use super::aggregate::LabelSet;
use super::paint::{QualityScores, StyleScores};
use crate::round::{RoundConfig, Stage, stage_work};
use crate::store::NewWorkItem;

/// `params_json` of a FINE_TUNE item (typed, so labels keep their short
/// f32 form instead of widened f64 digits).
#[derive(Debug, Serialize)]
struct FineTuneParams<'a> {
    epochs: u32,
    rehearsal: Rehearsal<'a>,
}

#[derive(Debug, Serialize)]
struct Rehearsal<'a> {
    sets: Vec<RehearsalSet<'a>>,
}

#[derive(Debug, Serialize)]
struct RehearsalSet<'a> {
    sha256: &'a str,
    labels: Vec<Option<f32>>,
}

/// One FINE_TUNE item per participant: inputs `[policy, style sets…]`,
/// params `{"epochs": n, "rehearsal": {"sets": [{"sha256", "labels"}]}}`.
/// A participant without a style in `scores` gets no rehearsal.
pub fn fine_tune_work(
    config: &RoundConfig,
    participants: &[i64],
    policy: &str,
    scores: &QualityScores,
    labels: &LabelSet,
) -> Vec<NewWorkItem> {
    let mut items = stage_work(Stage::FineTuning, config, participants, Some(policy));
    for item in &mut items {
        let Some(style) = scores
            .styles
            .iter()
            .find(|s| Some(s.style_robot) == item.robot_id)
        else {
            continue;
        };
        let sets = rehearsal_sets(style, labels);
        for set in &sets {
            if !item.inputs.iter().any(|i| i == set.sha256) {
                item.inputs.push(set.sha256.to_owned());
            }
        }
        let params = FineTuneParams {
            epochs: config.fine_tune_epochs,
            rehearsal: Rehearsal { sets },
        };
        // Plain strings and numbers: serialising cannot fail.
        if let Ok(json) = serde_json::to_string(&params) {
            item.params_json = json;
        }
    }
    items
}

/// Per image set of `style`: its sha and, per frame, the map's label when
/// the map kept one, the painting passed the filter and the map came from a
/// peer, else `None`.
///
/// Why peers only: the robot's own frames already carry its own scenes with
/// their true torques; the farm's label of the same scene is noisier, and
/// rehearsing it pulls the policy off the truth. Measured by replaying the
/// default demo's fine-tuning (seed 0, 5 epochs): rehearsing every map of
/// its style gave suburb straight/turn MAE 0.0163/0.0206 (own frames alone:
/// 0.0088/0.0082), rehearsing peers' maps only 0.0050/0.0112.
fn rehearsal_sets<'a>(style: &'a StyleScores, labels: &LabelSet) -> Vec<RehearsalSet<'a>> {
    let own = format!("r{}/", style.style_robot);
    style
        .image_sets
        .iter()
        .map(|set| RehearsalSet {
            sha256: &set.sha256,
            labels: (0..set.frames as usize)
                .map(|f| {
                    let map = set.first_map as usize + f;
                    let passed = style.passed.get(map).copied().unwrap_or(false);
                    labels
                        .maps
                        .get(map)
                        .filter(|m| passed && !m.frame.starts_with(&own))
                        .and_then(|m| m.label)
                })
                .collect(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::aggregate::MapLabel;
    use crate::cloud::paint::ImageSetRef;
    use serde_json::json;

    fn map(m: usize, label: Option<f32>) -> MapLabel {
        // Map 3 comes from robot 7's own bundle, the others from robot 1's.
        let source = if m == 3 { 7 } else { 1 };
        MapLabel {
            map: m,
            frame: format!("r{source}/{m:06}"),
            label,
            median: label,
            kept: label.is_some(),
            reason: label.is_none().then(|| "too few inliers".to_owned()),
            votes: Vec::new(),
        }
    }

    fn style(robot: i64, sets: &[(&str, u32, u32)], passed: Vec<bool>) -> StyleScores {
        StyleScores {
            style_robot: robot,
            head: "h".into(),
            discriminator: "d".into(),
            image_sets: sets
                .iter()
                .map(|&(sha, first_map, frames)| ImageSetRef {
                    sha256: sha.into(),
                    first_map,
                    frames,
                })
                .collect(),
            scores: vec![0.5; passed.len()],
            pass_rate: 1.0,
            passed,
        }
    }

    #[test]
    fn each_robot_rehearses_its_peers_maps_in_its_own_style_with_kept_and_passed_labels() {
        let labels = LabelSet {
            version: 1,
            round: 1,
            map_set: "m".into(),
            bound: 0.1,
            min_labellers: 2,
            kept: 3,
            dropped: 1,
            maps: vec![
                map(0, Some(0.4)),
                map(1, None),
                map(2, Some(0.6)),
                map(3, Some(0.7)),
            ],
        };
        let scores = QualityScores {
            version: 1,
            round: 1,
            map_set: "m".into(),
            encoder: "e".into(),
            threshold: 0.5,
            styles: vec![
                style(
                    7,
                    &[("a0", 0, 2), ("a1", 2, 2)],
                    vec![true, true, false, true],
                ),
                style(8, &[("b0", 0, 4)], vec![true; 4]),
            ],
        };
        let items = fine_tune_work(&RoundConfig::default(), &[7, 8, 9], "p", &scores, &labels);
        assert_eq!(items.len(), 3);
        assert_eq!(items[0].inputs, vec!["p", "a0", "a1"]);
        let params: serde_json::Value = serde_json::from_str(&items[0].params_json).expect("json");
        assert_eq!(params["epochs"], 2);
        let sets = params["rehearsal"]["sets"].as_array().expect("sets");
        assert_eq!(sets[0]["sha256"], "a0");
        // Map 1 kept no label; map 2 failed robot 7's filter; map 3 is robot
        // 7's own scene, which its own frames already hold with the truth.
        assert_eq!(sets[0]["labels"], json!([0.4, null]));
        assert_eq!(sets[1]["labels"], json!([null, null]));
        let other: serde_json::Value = serde_json::from_str(&items[1].params_json).expect("json");
        assert_eq!(
            other["rehearsal"]["sets"][0]["labels"],
            json!([0.4, null, 0.6, 0.7])
        );
        // A participant without a style fine-tunes on its own frames only.
        assert_eq!(items[2].inputs, vec!["p"]);
        assert_eq!(items[2].params_json, r#"{"epochs":2}"#);
    }
}

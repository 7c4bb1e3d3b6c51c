//! The strategy of a round: pure policy deciding which robot gets which work
//! (Flower's `Strategy`, design "A round"). The coordinator asks it for the
//! items a stage queues; it reads configs, participants and the cloud's
//! verdicts, and touches neither the store nor the network.
//!
//! * [`stage_work`]: one item per participant for the robot-side stages;
//! * [`sub_round_work`]: the next federated generator sub-round;
//! * [`label_tasks`]: one LABEL item per painted image set, addressed to the
//!   robot whose style it shows (and to each robot without a style);
//! * [`fine_tune_work`]: the FINE_TUNE items (design step 9) with their
//!   rehearsal sets: each robot gets the assisted policy and, to mix into its
//!   own frames while it fine-tunes, the labelled augmented maps painted in
//!   its own style — the images it labelled, now with the aggregated labels,
//!   of the maps that came from its peers (docs/round.md, `FINE_TUNE`).
//!
//! Why rehearsal: a robot whose data lacks a situation forgets what the
//! assisted policy learnt about it when it fine-tunes on its own frames
//! alone (docs/round.md, `FINE_TUNE`, has the measurement). The images are
//! the robot's own style, where its discriminator passed them, so rehearsal
//! adds no style it has never seen and no frame of another robot.

use serde::Serialize;

use super::aggregate::LabelSet;
use super::quality::{QualityScores, StyleScores};
use crate::domain::RoundConfig;
use crate::domain::{Stage, WorkKind};
use crate::store::NewWorkItem;

/// `params_json` of a TRAIN_GENERATOR item (docs/round.md).
pub fn generator_params(config: &RoundConfig) -> serde_json::Value {
    serde_json::json!({"local_epochs": config.generator_local_epochs})
}

/// The work items robots get when a round enters `stage`: one per
/// participant for the robot-side stages (sub-round 0 of generator training,
/// uploads, fine-tuning); none for cloud-side stages. Labelling tasks are
/// queued by the labelling farm with their image sets, not here.
///
/// `shared_input`: the artifact the stage's work reads (the shared encoder
/// for generator training, the assisted policy for fine-tuning), if published.
pub fn stage_work(
    stage: Stage,
    config: &RoundConfig,
    participants: &[i64],
    shared_input: Option<&str>,
) -> Vec<NewWorkItem> {
    let (kind, params) = match stage {
        Stage::GeneratorTraining => (WorkKind::TrainGenerator, generator_params(config)),
        Stage::Uploads => (WorkKind::UploadArtifacts, serde_json::json!({})),
        Stage::FineTuning => (
            WorkKind::FineTune,
            serde_json::json!({"epochs": config.fine_tune_epochs}),
        ),
        Stage::Open
        | Stage::Augmenting
        | Stage::Labelling
        | Stage::PolicyTraining
        | Stage::Closed
        | Stage::Failed => return Vec::new(),
    };
    participants
        .iter()
        .map(|&robot| NewWorkItem {
            stage,
            kind,
            robot_id: Some(robot),
            sub_round: 0,
            inputs: shared_input.map(str::to_owned).into_iter().collect(),
            params_json: params.to_string(),
            max_attempts: config.max_attempts,
            lease_ms: config.lease_ms(),
        })
        .collect()
}

/// The items of generator sub-round `sub_round` (> 0), reading the encoder
/// the previous sub-round averaged.
pub fn sub_round_work(
    config: &RoundConfig,
    participants: &[i64],
    encoder: &str,
    sub_round: u32,
) -> Vec<NewWorkItem> {
    stage_work(
        Stage::GeneratorTraining,
        config,
        participants,
        Some(encoder),
    )
    .into_iter()
    .map(|item| NewWorkItem {
        sub_round,
        params_json: generator_params(config).to_string(),
        ..item
    })
    .collect()
}

/// The LABEL items of a round: one per image set, addressed to the robot
/// whose style it shows, and one per image set of every style for each robot
/// in `without_style` (a robot with no generator labels every painting, its
/// answers for a map averaged into one vote like every peer's; docs/round.md,
/// "LABEL").
pub fn label_tasks(
    config: &RoundConfig,
    scores: &QualityScores,
    without_style: &[i64],
) -> Vec<NewWorkItem> {
    let labellers =
        |style_robot: i64| std::iter::once(style_robot).chain(without_style.iter().copied());
    scores
        .styles
        .iter()
        .flat_map(|style| {
            labellers(style.style_robot).flat_map(move |robot| {
                style.image_sets.iter().map(move |set| NewWorkItem {
                    stage: Stage::Labelling,
                    kind: WorkKind::Label,
                    robot_id: Some(robot),
                    sub_round: 0,
                    inputs: vec![set.sha256.clone()],
                    params_json: serde_json::json!({
                        "frames": set.frames,
                        "style_robot": style.style_robot,
                        "map_set": scores.map_set,
                        "first_map": set.first_map,
                    })
                    .to_string(),
                    max_attempts: config.max_attempts,
                    lease_ms: config.lease_ms(),
                })
            })
        })
        .collect()
}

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
    /// Per frame, the map's source task type, so the robot can balance
    /// rehearsed situations like its own; absent when no map has one.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    tasks: Vec<Option<&'a str>>,
}

/// One FINE_TUNE item per participant: inputs `[policy, style sets…]`,
/// params `{"epochs": n, "rehearsal": {"sets": [{"sha256", "labels", "tasks"}]}}`.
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
/// rehearsing it pulls the policy off the truth (docs/round.md, `FINE_TUNE`).
fn rehearsal_sets<'a>(style: &'a StyleScores, labels: &'a LabelSet) -> Vec<RehearsalSet<'a>> {
    let own = format!("r{}/", style.style_robot);
    style
        .image_sets
        .iter()
        .map(|set| {
            let (labels_of, mut tasks): (Vec<Option<f32>>, Vec<Option<&str>>) = (set.first_map
                as usize..)
                .take(set.frames as usize)
                .map(|map| {
                    let passed = style.passed.get(map).copied().unwrap_or(false);
                    labels
                        .maps
                        .get(map)
                        .filter(|m| passed && !m.frame.starts_with(&own))
                        .and_then(|m| Some((m.label?, m.task.as_deref())))
                        .map_or((None, None), |(label, task)| (Some(label), task))
                })
                .unzip();
            if tasks.iter().all(Option::is_none) {
                tasks.clear();
            }
            RehearsalSet {
                sha256: &set.sha256,
                labels: labels_of,
                tasks,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_stages_queue_one_item_per_participant() {
        let config = RoundConfig::default();
        let items = stage_work(Stage::GeneratorTraining, &config, &[1, 2], Some("abc"));
        assert_eq!(items.len(), 2);
        assert_eq!(items[1].robot_id, Some(2));
        assert_eq!(items[0].inputs, vec!["abc".to_owned()]);
        assert_eq!(items[0].params_json, r#"{"local_epochs":1}"#);
        let fine = stage_work(Stage::FineTuning, &config, &[1], Some("p"));
        assert_eq!(fine[0].params_json, r#"{"epochs":2}"#);
        assert!(stage_work(Stage::Augmenting, &config, &[1, 2], None).is_empty());
    }

    #[test]
    fn label_tasks_cover_every_set_of_every_style() {
        let sets = [("a", 0, 32), ("b", 32, 8)];
        let scores = scores(
            [4, 7]
                .map(|robot| style(robot, &sets, vec![true; 40]))
                .to_vec(),
        );
        let tasks = label_tasks(&RoundConfig::default(), &scores, &[]);
        assert_eq!(tasks.len(), 4);
        assert_eq!(tasks[3].robot_id, Some(7));
        assert_eq!(tasks[3].inputs, vec!["b".to_owned()]);
        let params: serde_json::Value = serde_json::from_str(&tasks[3].params_json).expect("json");
        assert_eq!(
            params,
            serde_json::json!({"frames": 8, "style_robot": 7, "map_set": "m", "first_map": 32})
        );
    }

    #[test]
    fn a_robot_without_a_style_labels_every_set_of_every_style() {
        let sets = [("a", 0, 32), ("b", 32, 8)];
        let scores = scores(
            [4, 7]
                .map(|robot| style(robot, &sets, vec![true; 40]))
                .to_vec(),
        );
        let tasks = label_tasks(&RoundConfig::default(), &scores, &[9]);
        assert_eq!(tasks.len(), 8);
        let of_nine: Vec<(String, i64)> = tasks
            .iter()
            .filter(|t| t.robot_id == Some(9))
            .map(|t| {
                let params: serde_json::Value = serde_json::from_str(&t.params_json).expect("json");
                (
                    t.inputs[0].clone(),
                    params["style_robot"].as_i64().expect("style"),
                )
            })
            .collect();
        let expected = [("a", 4), ("b", 4), ("a", 7), ("b", 7)].map(|(s, r)| (s.to_owned(), r));
        assert_eq!(of_nine, expected);
    }

    fn scores(styles: Vec<StyleScores>) -> QualityScores {
        QualityScores {
            version: 1,
            round: 1,
            map_set: "m".into(),
            encoder: "e".into(),
            threshold: 0.5,
            styles,
        }
    }

    use crate::round::aggregate::MapLabel;
    use crate::round::quality::{ImageSetRef, StyleJudge};
    use serde_json::json;

    fn map(m: usize, label: Option<f32>) -> MapLabel {
        // Map 3 comes from robot 7's own bundle, the others from robot 1's.
        let source = if m == 3 { 7 } else { 1 };
        MapLabel {
            map: m,
            frame: format!("r{source}/{m:06}"),
            task: (m == 0).then(|| "obstacle".to_owned()),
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
            judge: StyleJudge::ClassColours,
            threshold: 0.4,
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
            weighting: crate::domain::LabelWeighting::Experience,
            kept: 3,
            dropped: 1,
            maps: vec![
                map(0, Some(0.4)),
                map(1, None),
                map(2, Some(0.6)),
                map(3, Some(0.7)),
            ],
        };
        let scores = scores(vec![
            style(
                7,
                &[("a0", 0, 2), ("a1", 2, 2)],
                vec![true, true, false, true],
            ),
            style(8, &[("b0", 0, 4)], vec![true; 4]),
        ]);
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
        // Each rehearsed frame carries its map's situation; a set without
        // one leaves the field out.
        assert_eq!(sets[0]["tasks"], json!(["obstacle", null]));
        assert!(sets[1].get("tasks").is_none());
        let other: serde_json::Value = serde_json::from_str(&items[1].params_json).expect("json");
        assert_eq!(
            other["rehearsal"]["sets"][0]["labels"],
            json!([0.4, null, 0.6, 0.7])
        );
        assert_eq!(
            other["rehearsal"]["sets"][0]["tasks"],
            json!(["obstacle", null, null, null])
        );
        // A participant without a style fine-tunes on its own frames only.
        assert_eq!(items[2].inputs, vec!["p"]);
        assert_eq!(items[2].params_json, r#"{"epochs":2}"#);
    }
}

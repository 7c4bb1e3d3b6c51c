//! Policy training (design steps 7–8): the robots' answers aggregated into a
//! LABEL_SET, then PilotNet trained on every kept (map, style) painted image
//! that passed its style's discriminator, labelled with the map's label, and
//! published as the ASSISTED_POLICY.

use candle_core::{Device, Tensor};
use parl_dat::checkpoint::{parameters_of, to_safetensors_bytes};
use parl_dat::encoding::image_from_rgb8;
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::train::{LoopConfig, MAX_TASK_REPEAT, TensorSource, balanced_indices, run_epochs};
use parl_proto::bundle::BundleIndex;
use parl_proto::v1::ArtifactKind;

use crate::domain::WorkKind;

use super::inputs::{
    blob, decode_images, json_of, robot_uploads, stored, stored_bundle_index, stored_json,
};
use super::{Cancel, CloudError, CloudResult, blocking, model_config, publish, seed};
use crate::domain::{LabelWeighting, RoundConfig};
use crate::round::aggregate::{Answer, LabelSet, MapToLabel, aggregate, label_set};
use crate::round::experience::Experience;
use crate::round::quality::QualityScores;
use crate::state::ServerState;
use crate::store::{LabelRow, WorkRow};

/// Assisted-policy mini-batch size (the robots' local IL uses the same).
const POLICY_BATCH: usize = 16;

/// The maps of the AUGMENTED_MAP_SET with their source tasks.
fn maps_to_label(index: &BundleIndex) -> Vec<MapToLabel> {
    index
        .frames
        .iter()
        .enumerate()
        .map(|(i, frame)| MapToLabel {
            frame: frame.clone(),
            task: index.source.get(i).and_then(|s| s.task.clone()),
        })
        .collect()
}

/// Every participant's experience, from the MAP_BUNDLE it uploaded.
async fn experience(
    state: &ServerState,
    round_id: i64,
    config: &RoundConfig,
    work: &[WorkRow],
) -> CloudResult<Experience> {
    if config.label_weighting == LabelWeighting::Equal {
        return Ok(Experience::equal());
    }
    let mut bundles = Vec::new();
    for upload in robot_uploads(&state.store, round_id, work).await? {
        let what = format!("MAP_BUNDLE of robot {}", upload.robot);
        let index = stored_bundle_index(&state.store, &upload.map_bundle, &what).await?;
        bundles.push((upload.robot, index));
    }
    Ok(Experience::of_bundles(
        config.label_weighting,
        bundles.iter().map(|(robot, index)| (*robot, index)),
    ))
}

/// Places every stored answer on its augmented map via its item's
/// `first_map` and `style_robot`.
pub fn answers_of(work: &[WorkRow], labels: &[LabelRow]) -> CloudResult<Vec<Answer>> {
    let mut answers = Vec::with_capacity(labels.len());
    for item in work.iter().filter(|w| w.kind == WorkKind::Label) {
        let params = json_of(&item.params_json, "LABEL params")?;
        let field = |name: &str| {
            params
                .get(name)
                .and_then(serde_json::Value::as_i64)
                .ok_or_else(|| CloudError::Task(format!("LABEL item {} has no {name}", item.id)))
        };
        let (first_map, style_robot) = (field("first_map")?, field("style_robot")?);
        answers.extend(
            labels
                .iter()
                .filter(|l| l.work_id == item.id)
                .map(|l| Answer {
                    map: (first_map + i64::from(l.frame_index)) as usize,
                    robot: l.robot_id,
                    work_item: item.id,
                    style_robot,
                    frame_index: l.frame_index,
                    torque: l.torque,
                }),
        );
    }
    Ok(answers)
}

/// The round's LABEL_SET: found in the store, or aggregated and stored.
pub async fn ensure_label_set(
    state: &ServerState,
    round_id: i64,
    config: &RoundConfig,
    work: &[WorkRow],
    scores: &QualityScores,
) -> CloudResult<LabelSet> {
    let store = &state.store;
    if let Some(labels) = stored_json(store, round_id, ArtifactKind::LabelSet, "LABEL_SET").await? {
        return Ok(labels);
    }
    let index = stored_bundle_index(store, &scores.map_set, "AUGMENTED_MAP_SET").await?;
    let answers = answers_of(work, &store.round_labels(round_id).await?)?;
    let experience = experience(state, round_id, config, work).await?;
    let maps = aggregate(
        &maps_to_label(&index),
        &answers,
        config.aggregation_bound,
        config.min_labellers,
        &experience,
    );
    let set = label_set(
        round_id,
        &scores.map_set,
        config.aggregation_bound,
        config.min_labellers,
        config.label_weighting,
        maps,
    );
    let json = serde_json::to_vec(&set).map_err(|e| CloudError::Task(e.to_string()))?;
    publish(state, round_id, vec![(ArtifactKind::LabelSet, json)]).await?;
    tracing::info!(
        round = round_id,
        kept = set.kept,
        dropped = set.dropped,
        answers = answers.len(),
        weighting = ?set.weighting,
        "labels aggregated"
    );
    Ok(set)
}

/// The round's ASSISTED_POLICY: found in the store, or trained and stored.
pub async fn ensure_assisted_policy(
    state: &ServerState,
    round_id: i64,
    config: &RoundConfig,
    scores: &QualityScores,
    labels: &LabelSet,
    cancel: &Cancel,
) -> CloudResult<String> {
    let store = &state.store;
    if let Some(policy) = stored(store, round_id, ArtifactKind::AssistedPolicy).await? {
        return Ok(policy);
    }
    let mut sets = Vec::new();
    for style in &scores.styles {
        for set in &style.image_sets {
            sets.push(blob(store, &set.sha256).await?);
        }
    }
    let started = std::time::Instant::now();
    let (config, scores, labels, cancel) = (
        config.clone(),
        scores.clone(),
        labels.clone(),
        cancel.clone(),
    );
    let bytes = blocking(state, "policy_training", move || {
        train(&config, round_id, &scores, &labels, &sets, &cancel)
    })
    .await?;
    let sha = publish(state, round_id, vec![(ArtifactKind::AssistedPolicy, bytes)])
        .await?
        .into_iter()
        .next()
        .ok_or_else(|| CloudError::Task("no assisted policy stored".into()))?;
    tracing::info!(round = round_id, seconds = started.elapsed().as_secs_f32(), sha256 = %sha, "assisted policy published");
    Ok(sha)
}

/// One image the assisted policy trains on.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelledImage {
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// The map's label.
    pub torque: f32,
    /// The map's source task type, when tagged.
    pub task: Option<String>,
}

/// The training set: every painted image of a kept map whose style's
/// discriminator passed it, with the map's label. `sets` are the image sets
/// in the order `scores` lists them.
pub fn training_set(
    config: &RoundConfig,
    scores: &QualityScores,
    labels: &LabelSet,
    sets: &[Vec<u8>],
) -> CloudResult<Vec<LabelledImage>> {
    let mut out = Vec::new();
    let mut bytes = sets.iter();
    for style in &scores.styles {
        for set in &style.image_sets {
            let data = bytes
                .next()
                .ok_or_else(|| CloudError::Task("an image set is missing".into()))?;
            let images = decode_images(
                data,
                config.image_height,
                config.image_width,
                "GENERATED_IMAGE_SET",
            )?;
            for (f, rgb) in images.into_iter().enumerate() {
                let map = set.first_map as usize + f;
                let Some((torque, task)) =
                    labels.maps.get(map).and_then(|m| Some((m.label?, &m.task)))
                else {
                    continue;
                };
                if style.passed.get(map).copied().unwrap_or(false) {
                    out.push(LabelledImage {
                        rgb,
                        torque,
                        task: task.clone(),
                    });
                }
            }
        }
    }
    Ok(out)
}

/// Trains the assisted policy on [`training_set`] and returns its safetensors.
pub fn train(
    config: &RoundConfig,
    round_id: i64,
    scores: &QualityScores,
    labels: &LabelSet,
    sets: &[Vec<u8>],
    cancel: &Cancel,
) -> CloudResult<Vec<u8>> {
    let model = model_config(config)?;
    let dev = Device::Cpu;
    let (h, w) = (config.image_height as usize, config.image_width as usize);
    let images = training_set(config, scores, labels, sets)?;
    if images.is_empty() {
        return Err(CloudError::Input(format!(
            "no labelled image to train the assisted policy on: {} of {} maps kept a label, \
             pass rates of the quality filter (style: rate at threshold) {:?}",
            labels.kept,
            labels.maps.len(),
            scores
                .styles
                .iter()
                .map(|s| (s.style_robot, s.pass_rate, s.threshold))
                .collect::<Vec<_>>(),
        )));
    }
    // Task-balanced like the robots' own policies: a peer's stopped car is a
    // few percent of the maps and would otherwise be met by never steering.
    let tasks: Vec<Option<&str>> = images.iter().map(|i| i.task.as_deref()).collect();
    let order = balanced_indices(&tasks, MAX_TASK_REPEAT);
    let tensors = order
        .iter()
        .map(|&i| image_from_rgb8(&images[i].rgb, h, w, &dev))
        .collect::<parl_dat::Result<Vec<_>>>()?;
    let torques: Vec<f32> = order.iter().map(|&i| images[i].torque).collect();
    let n = torques.len();
    let data = TensorSource::new(vec![
        Tensor::stack(&tensors, 0)?,
        Tensor::from_vec(torques, n, &dev)?,
    ])?;
    let mut trainer = PolicyTrainer::new(
        &model.policy,
        model.policy_adam,
        seed(round_id, "assisted policy"),
        &dev,
    )?;
    let shuffle = seed(round_id, "assisted policy shuffle");
    for epoch in 0..config.assisted_policy_epochs {
        cancel.check()?;
        let losses = run_epochs(
            &mut trainer,
            &data,
            &LoopConfig {
                epochs: 1,
                batch_size: POLICY_BATCH,
                seed: shuffle.wrapping_add(u64::from(epoch)),
                progress: false,
            },
            None,
        )?;
        tracing::info!(
            round = round_id,
            epoch,
            samples = n,
            mse = ?losses.last().and_then(|l| l.get("mse")),
            "assisted policy epoch"
        );
    }
    Ok(to_safetensors_bytes(&parameters_of(trainer.vars())?)?)
}

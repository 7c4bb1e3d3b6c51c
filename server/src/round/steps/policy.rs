//! Policy training (design steps 7–8): the robots' answers aggregated into a
//! LABEL_SET, then PilotNet trained on every kept (map, style) painted image
//! that passed its style's discriminator, labelled with the map's label, and
//! published as the ASSISTED_POLICY.

use candle_core::{Device, Tensor};
use parl_dat::checkpoint::{parameters_of, to_safetensors_bytes};
use parl_dat::encoding::image_from_rgb8;
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_proto::bundle::BundleSplitter;
use parl_proto::v1::ArtifactKind;

use crate::domain::WorkKind;

use super::inputs::{blob, decode_images, json_of, stored, stored_json};
use super::{Cancel, CloudError, CloudResult, blocking, model_config, publish, seed};
use crate::domain::RoundConfig;
use crate::round::aggregate::{Answer, LabelSet, aggregate, label_set};
use crate::round::quality::QualityScores;
use crate::state::ServerState;
use crate::store::{LabelRow, WorkRow};

/// Assisted-policy mini-batch size (the robots' local IL uses the same).
const POLICY_BATCH: usize = 16;

/// The frame names of a bundle, from its index.
fn frame_names(bytes: &[u8]) -> CloudResult<Vec<String>> {
    let mut splitter = BundleSplitter::new();
    splitter
        .feed(bytes)
        .map_err(|e| CloudError::Task(format!("stored AUGMENTED_MAP_SET: {e}")))?;
    splitter
        .finish()
        .map(|index| index.frames)
        .map_err(|e| CloudError::Task(format!("stored AUGMENTED_MAP_SET: {e}")))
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
    let frames = frame_names(&blob(store, &scores.map_set).await?)?;
    let answers = answers_of(work, &store.round_labels(round_id).await?)?;
    let maps = aggregate(
        &frames,
        &answers,
        config.aggregation_bound,
        config.min_labellers,
    );
    let set = label_set(
        round_id,
        &scores.map_set,
        config.aggregation_bound,
        config.min_labellers,
        maps,
    );
    let json = serde_json::to_vec(&set).map_err(|e| CloudError::Task(e.to_string()))?;
    publish(state, round_id, vec![(ArtifactKind::LabelSet, json)]).await?;
    tracing::info!(
        round = round_id,
        kept = set.kept,
        dropped = set.dropped,
        answers = answers.len(),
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
    let bytes =
        blocking(move || train(&config, round_id, &scores, &labels, &sets, &cancel)).await?;
    let sha = publish(state, round_id, vec![(ArtifactKind::AssistedPolicy, bytes)])
        .await?
        .into_iter()
        .next()
        .ok_or_else(|| CloudError::Task("no assisted policy stored".into()))?;
    tracing::info!(round = round_id, seconds = started.elapsed().as_secs_f32(), sha256 = %sha, "assisted policy published");
    Ok(sha)
}

/// The training set: every painted image of a kept map whose style's
/// discriminator passed it, with the map's label. `sets` are the image sets
/// in the order `scores` lists them.
pub fn training_set(
    config: &RoundConfig,
    scores: &QualityScores,
    labels: &LabelSet,
    sets: &[Vec<u8>],
) -> CloudResult<(Vec<Vec<u8>>, Vec<f32>)> {
    let (mut frames, mut torques) = (Vec::new(), Vec::new());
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
                let label = labels.maps.get(map).and_then(|m| m.label);
                let passed = style.passed.get(map).copied().unwrap_or(false);
                if let (Some(label), true) = (label, passed) {
                    frames.push(rgb);
                    torques.push(label);
                }
            }
        }
    }
    Ok((frames, torques))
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
    let (frames, torques) = training_set(config, scores, labels, sets)?;
    if frames.is_empty() {
        return Err(CloudError::Input(format!(
            "no labelled image to train the assisted policy on: {} of {} maps kept a label, \
             pass rates of the quality filter {:?} at threshold {}",
            labels.kept,
            labels.maps.len(),
            scores
                .styles
                .iter()
                .map(|s| s.pass_rate)
                .collect::<Vec<_>>(),
            scores.threshold
        )));
    }
    let images = frames
        .iter()
        .map(|rgb| image_from_rgb8(rgb, h, w, &dev))
        .collect::<parl_dat::Result<Vec<_>>>()?;
    let n = torques.len();
    let data = TensorSource::new(vec![
        Tensor::stack(&images, 0)?,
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

//! Style augmentation and quality filter (design steps 5–6): every augmented
//! map painted by E_final ∘ H_j for every robot j and scored by D_j. Stores
//! the painted images as GENERATED_IMAGE_SETs, one per LABEL item (style j,
//! at most `label_task_frames` consecutive maps), and the filter's verdicts
//! as QUALITY_SCORES, in one transaction; the LABEL items follow from them.

use candle_core::{Device, Module};
use parl_dat::checkpoint::var_builder_from;
use parl_dat::discriminator::MultiscaleDiscriminator;
use parl_dat::encoding::{generator_input_batch, image_to_rgb8};
use parl_dat::generator::{Encoder, Generator, StyleHead};
use parl_proto::v1::{ArtifactKind, WorkKind};
use serde::{Deserialize, Serialize};

use super::inputs::{MapFrame, RobotUploads, blob, decode_maps, encode_images};
use super::{Artifacts, Cancel, CloudError, CloudResult, blocking, model_config, publish};
use crate::round::{RoundConfig, Stage};
use crate::state::ServerState;
use crate::store::{NewWorkItem, sha256_hex};

/// Maps painted per forward pass.
const PAINT_BATCH: usize = 8;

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

/// One robot's style, as safetensors bytes.
#[derive(Debug, Clone)]
pub struct StyleInputs {
    /// Client id.
    pub robot: i64,
    /// Its STYLE_HEAD sha and bytes.
    pub head: (String, Vec<u8>),
    /// Its DISCRIMINATOR sha and bytes.
    pub discriminator: (String, Vec<u8>),
}

/// A style's painted maps: RGB8 frames and scores, by map index.
#[derive(Debug, Clone)]
pub struct PaintedStyle {
    /// Interleaved RGB8 frames.
    pub frames: Vec<Vec<u8>>,
    /// Clamped scores.
    pub scores: Vec<f32>,
}

/// The round's quality scores: found in the store, or painted, scored and
/// stored with their image sets.
pub async fn ensure_painted(
    state: &ServerState,
    round_id: i64,
    config: &RoundConfig,
    uploads: &[RobotUploads],
    map_set: &str,
    encoder: &str,
    cancel: &Cancel,
) -> CloudResult<QualityScores> {
    let store = &state.store;
    if let Some(existing) = store
        .cloud_artifacts(round_id, ArtifactKind::QualityScores as i32)
        .await?
        .first()
    {
        let bytes = blob(store, &existing.sha256).await?;
        return serde_json::from_slice(&bytes)
            .map_err(|e| CloudError::Task(format!("stored QUALITY_SCORES: {e}")));
    }
    let set_bytes = blob(store, map_set).await?;
    let encoder_bytes = blob(store, encoder).await?;
    let mut styles = Vec::with_capacity(uploads.len());
    for upload in uploads {
        styles.push(StyleInputs {
            robot: upload.robot,
            head: (upload.head.clone(), blob(store, &upload.head).await?),
            discriminator: (
                upload.discriminator.clone(),
                blob(store, &upload.discriminator).await?,
            ),
        });
    }
    let started = std::time::Instant::now();
    let (config, cancel, map_set, encoder) = (
        config.clone(),
        cancel.clone(),
        map_set.to_owned(),
        encoder.to_owned(),
    );
    let (artifacts, scores) = blocking(move || {
        let (_, maps) = decode_maps(
            &set_bytes,
            config.image_height,
            config.image_width,
            "AUGMENTED_MAP_SET",
        )?;
        let painted = styles
            .iter()
            .map(|style| paint_style(&config, &maps, &encoder_bytes, style, &cancel))
            .collect::<CloudResult<Vec<_>>>()?;
        package(
            &config, round_id, &map_set, &encoder, &maps, &styles, &painted,
        )
    })
    .await?;
    publish(state, round_id, artifacts).await?;
    tracing::info!(
        round = round_id,
        seconds = started.elapsed().as_secs_f32(),
        pass_rates = ?scores.styles.iter().map(|s| s.pass_rate).collect::<Vec<_>>(),
        "maps painted and scored"
    );
    Ok(scores)
}

/// Paints every map with E ∘ H_j and scores it with D_j.
pub fn paint_style(
    config: &RoundConfig,
    maps: &[MapFrame],
    encoder: &[u8],
    style: &StyleInputs,
    cancel: &Cancel,
) -> CloudResult<PaintedStyle> {
    let model = model_config(config)?;
    let dev = Device::Cpu;
    let (h, w) = (config.image_height as usize, config.image_width as usize);
    let what = |kind: &str| format!("robot {}'s {kind}", style.robot);
    let load = |specs: parl_dat::checkpoint::TensorSpecs, bytes: &[u8], kind: &str| {
        let params = super::inputs::parameters(&specs, bytes, &what(kind))?;
        Ok::<_, CloudError>(var_builder_from(&params, &specs, &dev)?)
    };
    let generator = Generator::new(
        &model.generator,
        load(
            Encoder::tensor_specs(&model.generator)?,
            encoder,
            "shared encoder",
        )?,
        load(
            StyleHead::tensor_specs(&model.generator)?,
            &style.head.1,
            "STYLE_HEAD",
        )?,
    )?;
    let discriminator = MultiscaleDiscriminator::new(
        &model.discriminator,
        load(
            MultiscaleDiscriminator::tensor_specs(&model.discriminator)?,
            &style.discriminator.1,
            "DISCRIMINATOR",
        )?,
    )?;
    let mut out = PaintedStyle {
        frames: Vec::with_capacity(maps.len()),
        scores: Vec::with_capacity(maps.len()),
    };
    for batch in maps.chunks(PAINT_BATCH) {
        cancel.check()?;
        let pairs: Vec<(&[u8], &[u32])> = batch
            .iter()
            .map(|m| (m.semantic.as_slice(), m.instances.as_slice()))
            .collect();
        let cond = generator_input_batch(&pairs, h, w, model.num_classes, &dev)?;
        let frames = generator.forward(&cond)?;
        let scores = discriminator.score(&cond, &frames)?.to_vec1::<f32>()?;
        for (i, score) in scores.into_iter().enumerate() {
            out.frames.push(image_to_rgb8(&frames.get(i)?)?);
            out.scores.push(if score.is_finite() {
                score.clamp(0., 1.)
            } else {
                0.
            });
        }
    }
    Ok(out)
}

/// The image sets of every style (split per LABEL item) and the quality
/// scores naming them, ready to store.
pub fn package(
    config: &RoundConfig,
    round_id: i64,
    map_set: &str,
    encoder: &str,
    maps: &[MapFrame],
    styles: &[StyleInputs],
    painted: &[PaintedStyle],
) -> CloudResult<(Artifacts, QualityScores)> {
    let chunk = config.label_task_frames.max(1) as usize;
    let mut artifacts = Vec::new();
    let mut scores = QualityScores {
        version: 1,
        round: round_id,
        map_set: map_set.to_owned(),
        encoder: encoder.to_owned(),
        threshold: config.filter_threshold,
        styles: Vec::with_capacity(styles.len()),
    };
    for (style, paint) in styles.iter().zip(painted) {
        let mut image_sets = Vec::new();
        for (c, frames) in paint.frames.chunks(chunk).enumerate() {
            let first = c * chunk;
            let named: Vec<(String, Vec<u8>)> = frames
                .iter()
                .zip(&maps[first..])
                .map(|(rgb, map)| (format!("{}@r{}", map.name, style.robot), rgb.clone()))
                .collect();
            let bytes = encode_images(&named, config.image_height, config.image_width)?;
            image_sets.push(ImageSetRef {
                sha256: sha256_hex(&bytes),
                first_map: first as u32,
                frames: frames.len() as u32,
            });
            artifacts.push((ArtifactKind::GeneratedImageSet, bytes));
        }
        let passed: Vec<bool> = paint
            .scores
            .iter()
            .map(|&s| s >= config.filter_threshold)
            .collect();
        let pass_rate = passed.iter().filter(|&&p| p).count() as f32 / passed.len().max(1) as f32;
        scores.styles.push(StyleScores {
            style_robot: style.robot,
            head: style.head.0.clone(),
            discriminator: style.discriminator.0.clone(),
            image_sets,
            scores: paint.scores.clone(),
            passed,
            pass_rate,
        });
    }
    let json = serde_json::to_vec(&scores).map_err(|e| CloudError::Task(e.to_string()))?;
    artifacts.push((ArtifactKind::QualityScores, json));
    Ok((artifacts, scores))
}

/// The LABEL items of a round: one per image set, addressed to the robot
/// whose style it shows (docs/round.md, "LABEL").
pub fn label_tasks(config: &RoundConfig, scores: &QualityScores) -> Vec<NewWorkItem> {
    scores
        .styles
        .iter()
        .flat_map(|style| {
            style.image_sets.iter().map(move |set| NewWorkItem {
                stage: Stage::Labelling,
                kind: WorkKind::Label,
                robot_id: Some(style.style_robot),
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
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_tasks_cover_every_set_of_every_style() {
        let config = RoundConfig::default();
        let set = |first_map, frames| ImageSetRef {
            sha256: format!("{first_map:064}"),
            first_map,
            frames,
        };
        let scores = QualityScores {
            version: 1,
            round: 1,
            map_set: "m".into(),
            encoder: "e".into(),
            threshold: 0.5,
            styles: [4, 7]
                .map(|robot| StyleScores {
                    style_robot: robot,
                    head: "h".into(),
                    discriminator: "d".into(),
                    image_sets: vec![set(0, 32), set(32, 8)],
                    scores: vec![0.5; 40],
                    passed: vec![true; 40],
                    pass_rate: 1.,
                })
                .to_vec(),
        };
        let tasks = label_tasks(&config, &scores);
        assert_eq!(tasks.len(), 4);
        assert_eq!(tasks[3].robot_id, Some(7));
        let params: serde_json::Value = serde_json::from_str(&tasks[3].params_json).expect("json");
        assert_eq!(
            params,
            serde_json::json!({"frames": 8, "style_robot": 7, "map_set": "m", "first_map": 32})
        );
    }
}

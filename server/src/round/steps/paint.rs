//! Style augmentation and quality filter (design steps 5–6): every augmented
//! map painted by E_final ∘ H_j for every robot j and judged by j's quality
//! filter (its class colours and calibrated threshold, from its
//! DATASET_STATS), or by D_j where robot j uploaded none. Stores
//! the painted images as GENERATED_IMAGE_SETs, one per LABEL item (style j,
//! at most `label_task_frames` consecutive maps), and the filter's verdicts
//! as QUALITY_SCORES, in one transaction; the LABEL items follow from them.

use candle_core::{Device, Module};
use parl_dat::checkpoint::var_builder_from;
use parl_dat::class_colours::StyleFilter;
use parl_dat::discriminator::MultiscaleDiscriminator;
use parl_dat::encoding::{generator_input_batch, image_to_rgb8, planar_from_rgb8};
use parl_dat::generator::{Encoder, Generator, StyleHead};
use parl_proto::v1::ArtifactKind;

use super::inputs::{MapFrame, RobotUploads, blob, decode_maps, encode_images, stored_json};
use super::{Artifacts, Cancel, CloudError, CloudResult, blocking, model_config, publish};
use crate::domain::RoundConfig;
pub use crate::round::quality::{ImageSetRef, QualityScores, StyleJudge, StyleScores};
use crate::state::ServerState;
use crate::store::sha256_hex;
use crate::validate::json::style_filter_of;

/// Maps painted per forward pass.
const PAINT_BATCH: usize = 8;

/// One robot's style, as safetensors bytes.
#[derive(Debug, Clone)]
pub struct StyleInputs {
    /// Client id.
    pub robot: i64,
    /// Its STYLE_HEAD sha and bytes.
    pub head: (String, Vec<u8>),
    /// Its DISCRIMINATOR sha and bytes.
    pub discriminator: (String, Vec<u8>),
    /// Its quality filter, when its DATASET_STATS carried one.
    pub filter: Option<StyleFilter>,
}

/// A style's painted maps: RGB8 frames and scores, by map index.
#[derive(Debug, Clone)]
pub struct PaintedStyle {
    /// Interleaved RGB8 frames.
    pub frames: Vec<Vec<u8>>,
    /// What scored them.
    pub judge: StyleJudge,
    /// The score a frame must reach.
    pub threshold: f32,
    /// Scores in [0, 1].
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
    if let Some(scores) = stored_json(
        store,
        round_id,
        ArtifactKind::QualityScores,
        "QUALITY_SCORES",
    )
    .await?
    {
        return Ok(scores);
    }
    let set_bytes = blob(store, map_set).await?;
    let encoder_bytes = blob(store, encoder).await?;
    let mut styles = Vec::with_capacity(uploads.len());
    for (robot, style) in uploads
        .iter()
        .filter_map(|u| u.style.as_ref().map(|s| (u.robot, s)))
    {
        let filter = match &style.dataset_stats {
            Some(sha) => {
                let stats: serde_json::Value = serde_json::from_slice(&blob(store, sha).await?)
                    .map_err(|e| {
                        CloudError::Input(format!("robot {robot}'s DATASET_STATS: {e}"))
                    })?;
                style_filter_of(&stats)
                    .map_err(|e| CloudError::Input(format!("robot {robot}'s DATASET_STATS: {e}")))?
            }
            None => None,
        };
        styles.push(StyleInputs {
            robot,
            head: (style.head.clone(), blob(store, &style.head).await?),
            discriminator: (
                style.discriminator.clone(),
                blob(store, &style.discriminator).await?,
            ),
            filter,
        });
    }
    if styles.is_empty() {
        return Err(CloudError::Input(format!(
            "round {round_id}: no robot uploaded a style (STYLE_HEAD and DISCRIMINATOR), so \
             there is nothing to paint the maps in"
        )));
    }
    let started = std::time::Instant::now();
    let (config, cancel, map_set, encoder) = (
        config.clone(),
        cancel.clone(),
        map_set.to_owned(),
        encoder.to_owned(),
    );
    let (artifacts, scores) = blocking(state, "painting", move || {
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

/// What scores one style's paintings.
enum Scorer<'a> {
    ClassColours(&'a StyleFilter),
    Discriminator(MultiscaleDiscriminator),
}

/// Paints every map with E ∘ H_j and scores it with j's quality filter, or
/// with D_j against `filter_threshold` where j has none.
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
    // D_j is only built where it judges: a robot's own filter replaces it.
    let scorer = match &style.filter {
        Some(f) => Scorer::ClassColours(f),
        None => Scorer::Discriminator(MultiscaleDiscriminator::new(
            &model.discriminator,
            load(
                MultiscaleDiscriminator::tensor_specs(&model.discriminator)?,
                &style.discriminator.1,
                "DISCRIMINATOR",
            )?,
        )?),
    };
    let (judge, threshold) = match &scorer {
        Scorer::ClassColours(f) => (StyleJudge::ClassColours, f.threshold),
        Scorer::Discriminator(_) => (StyleJudge::Discriminator, config.filter_threshold),
    };
    let mut out = PaintedStyle {
        frames: Vec::with_capacity(maps.len()),
        judge,
        threshold,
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
        let rgb: Vec<Vec<u8>> = (0..batch.len())
            .map(|i| Ok(image_to_rgb8(&frames.get(i)?)?))
            .collect::<CloudResult<_>>()?;
        let scores = match &scorer {
            // Judged on the stored RGB8 frames, as the robot calibrated.
            Scorer::ClassColours(f) => rgb
                .iter()
                .zip(batch)
                .map(|(px, m)| f.colours.score(&planar_from_rgb8(px), &m.semantic))
                .collect::<Result<Vec<_>, _>>()?,
            Scorer::Discriminator(d) => d.score(&cond, &frames)?.to_vec1::<f32>()?,
        };
        out.frames.extend(rgb);
        out.scores.extend(scores.into_iter().map(|score| {
            if score.is_finite() {
                score.clamp(0., 1.)
            } else {
                0.
            }
        }));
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
        version: 2,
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
        let passed: Vec<bool> = paint.scores.iter().map(|&s| s >= paint.threshold).collect();
        let pass_rate = passed.iter().filter(|&&p| p).count() as f32 / passed.len().max(1) as f32;
        scores.styles.push(StyleScores {
            style_robot: style.robot,
            head: style.head.0.clone(),
            discriminator: style.discriminator.0.clone(),
            image_sets,
            judge: paint.judge,
            threshold: paint.threshold,
            scores: paint.scores.clone(),
            passed,
            pass_rate,
        });
    }
    let json = serde_json::to_vec(&scores).map_err(|e| CloudError::Task(e.to_string()))?;
    artifacts.push((ArtifactKind::QualityScores, json));
    Ok((artifacts, scores))
}

//! Semantic and instance maps for every training frame (design, "A round",
//! step 1): the generator trains on (maps → frame) pairs and the map bundle
//! is the only view of the data that leaves the robot, so a frame recorded
//! without maps gets predicted ones. The segmenter (`parl_dat::segmenter`)
//! is trained on the robot's frames that do have maps; instance ids are the
//! connected regions of thing classes, `class * 1000 + k` as `parl_sim`
//! writes them (stuff pixels 0).
//!
//! Every map is brought to the round's resolution here (nearest neighbour:
//! class ids must not be blended), because the generator and the cloud work
//! at that resolution.

use std::path::Path;

use candle_core::{Device, Tensor};
use image::imageops::FilterType;
use image::{GrayImage, ImageBuffer, Luma};
use parl_dat::optim::AdamConfig;
use parl_dat::segmenter::{SegmenterConfig, connected_instances};
use parl_dat::train::segmenter::SegmenterTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_sim::classes::{NO_INSTANCE, is_thing};
use parl_sim::dataset::Sample;
use parl_sim::render::InstanceMap;

use super::data::{DataError, frame_tensor};
use super::progress::SegmentationDone;

/// Why maps could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SegmentationError {
    /// Nothing to learn the segmenter from.
    #[error(
        "none of the {frames} training frames has a semantic map: the generator and the map \
         bundle need maps, and the segmenter that would predict them trains on frames that \
         have them (record some frames with `semantic/` maps)"
    )]
    NoMaps {
        /// Training frames.
        frames: usize,
    },
    /// Tensor work failed.
    #[error(transparent)]
    Data(#[from] DataError),
}

impl From<parl_dat::Error> for SegmentationError {
    fn from(e: parl_dat::Error) -> Self {
        Self::Data(DataError::Tensor(e))
    }
}

impl From<candle_core::Error> for SegmentationError {
    fn from(e: candle_core::Error) -> Self {
        Self::Data(DataError::Candle(e))
    }
}

/// How the segmenter trains.
#[derive(Debug, Clone)]
pub struct SegmentationConfig {
    /// Epochs over the frames with maps.
    pub epochs: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Seeds initialisation and shuffling.
    pub seed: u64,
    /// Draw a progress bar.
    pub progress: bool,
}

/// Thing classes of the world's class table (instance ids are given to these).
pub fn thing_classes() -> Vec<u8> {
    (0..=254u8).filter(|&c| is_thing(c)).collect()
}

/// Instance ids of a semantic map: connected thing regions, `class * 1000 + k`,
/// stuff pixels 0 (as `parl_sim` records them).
pub fn instances_of(semantic: &GrayImage, things: &[u8]) -> InstanceMap {
    let (w, h) = semantic.dimensions();
    let ids = connected_instances(semantic.as_raw(), h as usize, w as usize, things);
    let raw: Vec<u16> = ids
        .into_iter()
        .map(|id| if id < 1000 { NO_INSTANCE } else { id as u16 })
        .collect();
    ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(w, h, raw)
        .unwrap_or_else(|| ImageBuffer::new(w, h))
}

/// Brings every map of `samples` to `height`×`width` and derives a missing
/// instance map from its semantic map; returns how many samples lack a
/// semantic map.
fn normalise(samples: &mut [Sample], height: u32, width: u32, things: &[u8]) -> usize {
    let mut missing = 0;
    for s in samples.iter_mut() {
        let Some(semantic) = s.semantic.take() else {
            s.instance = None;
            missing += 1;
            continue;
        };
        let resize = semantic.dimensions() != (width, height);
        let semantic = if resize {
            image::imageops::resize(&semantic, width, height, FilterType::Nearest)
        } else {
            semantic
        };
        let instance = match s.instance.take() {
            Some(i) if i.dimensions() == (width, height) => i,
            Some(i) if resize => image::imageops::resize(&i, width, height, FilterType::Nearest),
            _ => instances_of(&semantic, things),
        };
        s.semantic = Some(semantic);
        s.instance = Some(instance);
    }
    missing
}

/// Gives every sample of `samples` semantic and instance maps at
/// `height`×`width`, training a segmenter of `seg_cfg` (checkpointed in
/// `checkpoint`, so a restart resumes or reuses it) on the frames that have
/// maps when some lack them. `None` when no frame needed predicting.
pub fn ensure_maps(
    samples: &mut [Sample],
    seg_cfg: &SegmenterConfig,
    height: usize,
    width: usize,
    cfg: &SegmentationConfig,
    checkpoint: &Path,
    on_epoch: &mut dyn FnMut(usize, f32),
) -> Result<Option<SegmentationDone>, SegmentationError> {
    let things = thing_classes();
    let missing = normalise(samples, height as u32, width as u32, &things);
    if missing == 0 {
        return Ok(None);
    }
    if missing == samples.len() {
        return Err(SegmentationError::NoMaps {
            frames: samples.len(),
        });
    }
    let device = Device::Cpu;
    let mut frames = Vec::new();
    let mut labels = Vec::new();
    for s in samples.iter() {
        if let Some(semantic) = &s.semantic {
            frames.push(frame_tensor(&s.rgb, height, width, &device)?);
            labels.extend(semantic.as_raw().iter().map(|&c| u32::from(c)));
        }
    }
    let n = frames.len();
    let source = TensorSource::new(vec![
        Tensor::stack(&frames, 0)?,
        Tensor::from_vec(labels, (n, height, width), &device)?,
    ])?;
    let mut trainer = SegmenterTrainer::new(seg_cfg, AdamConfig::default(), cfg.seed, &device)?;
    let mut history = Vec::new();
    for epoch in 1..=cfg.epochs {
        let loop_cfg = LoopConfig {
            epochs: epoch,
            batch_size: cfg.batch_size,
            seed: cfg.seed,
            progress: cfg.progress,
        };
        history = run_epochs(&mut trainer, &source, &loop_cfg, Some(checkpoint))?;
        let loss = history
            .last()
            .and_then(|h| h.get("cross_entropy"))
            .unwrap_or(f32::NAN);
        on_epoch(epoch, loss);
    }
    let without: Vec<usize> = (0..samples.len())
        .filter(|&i| samples[i].semantic.is_none())
        .collect();
    for chunk in without.chunks(16) {
        let batch = chunk
            .iter()
            .map(|&i| frame_tensor(&samples[i].rgb, height, width, &device))
            .collect::<Result<Vec<_>, _>>()?;
        let predicted = trainer.net().predict(&Tensor::stack(&batch, 0)?)?;
        for (&i, labels) in chunk.iter().zip(predicted) {
            let semantic = GrayImage::from_raw(width as u32, height as u32, labels)
                .unwrap_or_else(|| GrayImage::new(width as u32, height as u32));
            samples[i].instance = Some(instances_of(&semantic, &things));
            samples[i].semantic = Some(semantic);
        }
    }
    Ok(Some(SegmentationDone {
        trained_on: n,
        segmented: without.len(),
        epoch_losses: history
            .iter()
            .map(|h| h.get("cross_entropy").unwrap_or(f32::NAN))
            .collect(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_sim::frames::{RecordingConfig, record};

    fn samples(n: usize) -> Vec<Sample> {
        let env = parl_sim::environments::by_name("downtown").expect("built-in");
        let cfg = RecordingConfig {
            height: 16,
            width: 32,
            ..RecordingConfig::default()
        };
        record(&env, 2, n, cfg)
            .into_iter()
            .map(Sample::from)
            .collect()
    }

    fn cfg() -> SegmentationConfig {
        SegmentationConfig {
            epochs: 2,
            batch_size: 4,
            seed: 0,
            progress: false,
        }
    }

    #[test]
    fn frames_without_maps_get_valid_predicted_maps() -> anyhow::Result<()> {
        let mut s = samples(6);
        for x in &mut s[4..] {
            x.semantic = None;
            x.instance = None;
        }
        let dir = tempfile::tempdir()?;
        let seg = SegmenterConfig::tiny();
        let done = ensure_maps(&mut s, &seg, 16, 32, &cfg(), dir.path(), &mut |_, _| {})?
            .expect("two frames were segmented");
        assert_eq!((done.trained_on, done.segmented), (4, 2));
        assert_eq!(done.epoch_losses.len(), 2);
        for x in &s {
            let sem = x.semantic.as_ref().expect("semantic");
            let inst = x.instance.as_ref().expect("instance");
            assert_eq!(sem.dimensions(), (32, 16));
            for (&c, &i) in sem.as_raw().iter().zip(inst.as_raw()) {
                assert!(usize::from(c) < 20);
                assert!(i == 0 || (i / 1000) as u8 == c && is_thing(c), "{c} {i}");
            }
        }
        // Recorded maps are kept as they were.
        assert_eq!(s[0].semantic, samples(6)[0].semantic);
        Ok(())
    }

    #[test]
    fn no_maps_at_all_is_a_clear_error_and_complete_maps_need_no_segmenter() -> anyhow::Result<()> {
        let dir = tempfile::tempdir()?;
        let seg = SegmenterConfig::tiny();
        let mut s = samples(3);
        assert!(ensure_maps(&mut s, &seg, 16, 32, &cfg(), dir.path(), &mut |_, _| {})?.is_none());
        for x in &mut s {
            x.semantic = None;
        }
        let err = ensure_maps(&mut s, &seg, 16, 32, &cfg(), dir.path(), &mut |_, _| {})
            .expect_err("no maps to learn from");
        assert!(
            err.to_string().contains("none of the 3 training frames"),
            "{err}"
        );
        Ok(())
    }

    #[test]
    fn instances_number_connected_thing_regions() {
        let mut sem = GrayImage::new(4, 1);
        sem.as_mut().copy_from_slice(&[13, 0, 13, 13]);
        let inst = instances_of(&sem, &thing_classes());
        assert_eq!(inst.as_raw(), &vec![13000, 0, 13001, 13001]);
    }
}

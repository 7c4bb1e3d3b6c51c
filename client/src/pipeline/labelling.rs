//! The labelling farm's robot side (design, "A round", step 7): the robot's
//! local IL policy steers every generated frame of a GENERATED_IMAGE_SET
//! (augmented maps painted in the robot's own style, where that policy is
//! competent); one torque per frame goes back with `SubmitLabels`.

use std::io::Read;
use std::path::Path;

use candle_core::{Device, Tensor};
use image::RgbImage;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_proto::bundle::{BundleSplitter, Layer};

use super::data::frame_tensor;

/// Why an image set cannot be labelled.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// Not a bundle of RGB images.
    #[error("image set {path}: {problem}")]
    BadSet {
        /// The downloaded file.
        path: String,
        /// What is wrong.
        problem: String,
    },
    /// The policy failed.
    #[error("policy: {0}")]
    Policy(String),
}

fn bad(path: &Path, problem: impl Into<String>) -> LabelError {
    LabelError::BadSet {
        path: path.display().to_string(),
        problem: problem.into(),
    }
}

/// The RGB frames of a GENERATED_IMAGE_SET file (layer `image`), in order.
pub fn read_image_set(path: &Path) -> Result<Vec<RgbImage>, LabelError> {
    let mut file = std::fs::File::open(path).map_err(|e| bad(path, e.to_string()))?;
    let mut splitter = BundleSplitter::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut frames = Vec::new();
    loop {
        let n = file.read(&mut buf).map_err(|e| bad(path, e.to_string()))?;
        if n == 0 {
            break;
        }
        for member in splitter
            .feed(&buf[..n])
            .map_err(|e| bad(path, e.to_string()))?
        {
            if member.layer != Layer::Image {
                return Err(bad(
                    path,
                    format!(
                        "frame {} has a {:?} layer; an image set holds only `image`",
                        member.frame, member.layer
                    ),
                ));
            }
            let img = image::load_from_memory(&member.png)
                .map_err(|e| bad(path, format!("frame {}: {e}", member.frame)))?;
            let image::DynamicImage::ImageRgb8(rgb) = img else {
                return Err(bad(
                    path,
                    format!(
                        "frame {} is {:?}, need 8-bit RGB",
                        member.frame,
                        img.color()
                    ),
                ));
            };
            frames.push(rgb);
        }
    }
    let index = splitter.finish().map_err(|e| bad(path, e.to_string()))?;
    if index.layers != [Layer::Image] {
        return Err(bad(
            path,
            format!(
                "layers {:?}, an image set has exactly [image]",
                index.layers
            ),
        ));
    }
    Ok(frames)
}

/// The policy's torque for every frame, clamped to [0, 1] (the label range);
/// a non-finite output is an error, never a made-up label.
pub fn label_frames(
    net: &PilotNet,
    config: &PolicyConfig,
    frames: &[RgbImage],
    on_batch: &mut dyn FnMut(usize),
) -> Result<Vec<f32>, LabelError> {
    let device = Device::Cpu;
    let policy = |e: &dyn std::fmt::Display| LabelError::Policy(e.to_string());
    let mut out = Vec::with_capacity(frames.len());
    for chunk in frames.chunks(32) {
        let batch = chunk
            .iter()
            .map(|f| frame_tensor(f, config.height, config.width, &device))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| policy(&e))?;
        let batch = Tensor::stack(&batch, 0).map_err(|e| policy(&e))?;
        for t in net.predict(&batch).map_err(|e| policy(&e))? {
            if !t.is_finite() {
                return Err(LabelError::Policy(format!(
                    "frame {}: the local policy output {t}",
                    out.len()
                )));
            }
            out.push(t.clamp(0.0, 1.0));
        }
        on_batch(chunk.len());
    }
    Ok(out)
}

/// `n` uniform random torques in [0, 1] from `seed` (a faulty labeller).
pub fn random_labels(seed: u64, n: usize) -> Vec<f32> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    (0..n).map(|_| rng.random::<f32>()).collect()
}

//! Style fidelity of painted images (issue 19, "Models at a useful size"):
//! a style classifier trained on real frames of every robot's environment
//! says how often an image painted in robot j's style looks like robot j.
//! `parl demo` measures the cloud's paintings with it; `parl experiment`'s
//! augmentation study measures each method's samples.
//!
//! The classifier trains on [`reference_frames`]: task-balanced frames of
//! each environment, rendered for the measurement alone, not the robots'
//! recordings. A recording's situation mix differs by robot (downtown
//! drives almost no corner), so a classifier trained on recordings learns
//! the road's shape as well as the style: it took downtown's real corners
//! for mountain's and recognised 67 % of downtown's real held-out frames
//! (docs/quality.md, "Style fidelity").

pub mod classifier;

use anyhow::{Context, Result, bail};
use image::RgbImage;
use parl_dat::policy::PolicyConfig;
use parl_sim::environments;
use parl_sim::frames::balanced_eval_set;
use serde::Serialize;

use classifier::{ClassifierTraining, StyleClassifier};

/// Mixed into a run's master seed for the classifier's random streams, so
/// they differ from the policies' (which use the seed itself).
pub const CLASSIFIER_STREAM: u64 = 0x5717_e000;

/// Mixed into a run's master seed for the scenarios of the reference sets,
/// so they are none of the robots' training, validation or held-out drives.
const REFERENCE_SALT: u64 = 0x5717_e5e7;

/// Frames per task type (turn, obstacle, straight) of each environment's
/// reference set for the style classifier.
pub const REFERENCE_FRAMES_PER_TASK: usize = 150;

/// The style classifier's training frames: for each environment of `names`
/// (the robots', in robot order), a balanced set ([`balanced_eval_set`]) of
/// `per_task` frames of every task type, from scenarios of `seed` that no
/// robot drives. Every style then shows the same situations, so only the
/// style tells them apart.
pub fn reference_frames(
    names: &[impl AsRef<str>],
    seed: u64,
    per_task: usize,
    (height, width): (u32, u32),
) -> Result<Vec<Vec<RgbImage>>> {
    names
        .iter()
        .map(|name| {
            let name = name.as_ref();
            let env = environments::by_name(name)
                .with_context(|| format!("no built-in environment {name:?}"))?;
            Ok(
                balanced_eval_set(&env, seed ^ REFERENCE_SALT, per_task, height, width)
                    .into_iter()
                    .map(|f| f.rgb)
                    .collect(),
            )
        })
        .collect()
}

/// The classifier's verdicts on one robot's real frames and on the
/// paintings in its style.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RobotStyle {
    /// The robot.
    pub robot: String,
    /// Its real held-out frames classified.
    pub real_frames: usize,
    /// Share of them recognised as this robot's, in [0, 1].
    pub real_recognised: f32,
    /// Paintings in its style classified.
    pub painted: usize,
    /// Share of them recognised as this robot's, in [0, 1].
    pub painted_recognised: f32,
    /// Share of them taken for each robot's style, in robot order (a row of
    /// the confusion matrix; sums to 1).
    pub painted_as: Vec<f32>,
}

/// What the style classifier says of a fleet's paintings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StyleFidelity {
    /// Real frames it trained on, summed over robots.
    pub train_frames: usize,
    /// Its epochs.
    pub epochs: usize,
    /// Its mean cross-entropy in the last epoch.
    pub final_loss: f32,
    /// Per robot, in robot order.
    pub robots: Vec<RobotStyle>,
}

/// How long the classifier trains.
#[derive(Debug, Clone, Copy)]
pub struct ClassifierSteps {
    /// Mini-batches in all (rounded to whole epochs, at least one).
    pub steps: usize,
    /// Frames per mini-batch.
    pub batch: usize,
    /// Seeds initialisation and shuffling.
    pub seed: u64,
}

impl ClassifierSteps {
    /// Whole epochs over `frames` training frames that come nearest
    /// `steps` mini-batches, at least one.
    pub fn epochs(&self, frames: usize) -> usize {
        (self.steps / frames.div_ceil(self.batch).max(1)).max(1)
    }

    /// The training of [`StyleClassifier::train`] on `frames` frames.
    pub fn training(&self, frames: usize) -> ClassifierTraining {
        ClassifierTraining {
            epochs: self.epochs(frames),
            batch_size: self.batch,
            seed: self.seed,
        }
    }
}

/// Trains the classifier on `train[k]` (real frames of robot k's
/// environment: [`reference_frames`]) and classifies `heldout[k]` (its real
/// held-out frames) and `painted[k]` (images painted in its style).
pub fn measure(
    names: &[String],
    train: &[Vec<&RgbImage>],
    heldout: &[Vec<&RgbImage>],
    painted: &[Vec<RgbImage>],
    cfg: &PolicyConfig,
    sizes: ClassifierSteps,
) -> Result<StyleFidelity> {
    let robots = names.len();
    if train.len() != robots || heldout.len() != robots || painted.len() != robots {
        bail!(
            "style fidelity of {robots} robots needs real and painted frames of each, got {}, {} and {}",
            train.len(),
            heldout.len(),
            painted.len()
        );
    }
    let frames: usize = train.iter().map(Vec::len).sum();
    let training = sizes.training(frames);
    let classifier = StyleClassifier::train(train, cfg, training)?;
    let mut out = Vec::with_capacity(robots);
    for (k, name) in names.iter().enumerate() {
        let real = classifier
            .accuracy(&heldout[k], &vec![k; heldout[k].len()])?
            .unwrap_or(0.);
        let images: Vec<&RgbImage> = painted[k].iter().collect();
        let predicted = classifier.predict(&images)?;
        let mut painted_as = vec![0f32; robots];
        for &p in &predicted {
            painted_as[p] += 1.;
        }
        let n = predicted.len().max(1) as f32;
        painted_as.iter_mut().for_each(|v| *v /= n);
        out.push(RobotStyle {
            robot: name.clone(),
            real_frames: heldout[k].len(),
            real_recognised: real,
            painted: predicted.len(),
            painted_recognised: painted_as[k],
            painted_as,
        });
    }
    Ok(StyleFidelity {
        train_frames: frames,
        epochs: training.epochs,
        final_loss: classifier.epoch_losses.last().copied().unwrap_or(f32::NAN),
        robots: out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Robots whose frames are flat colours: the classifier tells them
    /// apart, so paintings in the right colour are recognised and paintings
    /// in a peer's colour are taken for the peer.
    #[test]
    fn paintings_in_a_peers_colour_are_taken_for_the_peer() -> Result<()> {
        let cfg = PolicyConfig::tiny();
        let flat = |r: u8, g: u8, b: u8, k: u8| {
            RgbImage::from_fn(cfg.width as u32, cfg.height as u32, move |x, y| {
                let n = ((x * 7 + y * 13 + u32::from(k) * 31) % 17) as u8;
                image::Rgb([
                    r.saturating_add(n),
                    g.saturating_add(n),
                    b.saturating_add(n),
                ])
            })
        };
        let red: Vec<RgbImage> = (0..24).map(|k| flat(200, 20, 20, k)).collect();
        let blue: Vec<RgbImage> = (0..24).map(|k| flat(20, 20, 200, k)).collect();
        let names = vec!["red".to_string(), "blue".to_string()];
        let train = vec![red[..16].iter().collect(), blue[..16].iter().collect()];
        let heldout = vec![red[16..].iter().collect(), blue[16..].iter().collect()];
        // Robot "blue"'s style painted in red: a painting that missed its style.
        let painted = vec![red[16..].to_vec(), red[16..20].to_vec()];
        let fidelity = measure(
            &names,
            &train,
            &heldout,
            &painted,
            &cfg,
            ClassifierSteps {
                steps: 60,
                batch: 8,
                seed: 3,
            },
        )?;
        let [r, b] = fidelity.robots.as_slice() else {
            panic!("two robots")
        };
        assert_eq!((r.real_frames, r.painted, b.painted), (8, 8, 4));
        assert_eq!(r.real_recognised, 1.0, "{fidelity:?}");
        assert_eq!(b.real_recognised, 1.0, "{fidelity:?}");
        assert_eq!(r.painted_recognised, 1.0, "{fidelity:?}");
        assert_eq!(b.painted_recognised, 0.0, "{fidelity:?}");
        assert_eq!(b.painted_as, vec![1.0, 0.0]);
        Ok(())
    }
}

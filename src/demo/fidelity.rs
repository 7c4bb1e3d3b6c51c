//! The demo's style fidelity: every image the cloud painted, by the robot
//! whose style it carries, classified by a style classifier trained on real
//! frames of the robots' environments ([`crate::fidelity`]) in the demo
//! process, never by PARL.

use anyhow::{Context, Result};
use image::RgbImage;
use parl_client::Connection;
use parl_client::pipeline::RobotOutcome;
use parl_client::pipeline::data::RobotData;
use parl_dat::policy::PolicyConfig;
use parl_server::round::quality::QualityScores;

use super::cloud;
use super::settings::DemoSettings;
use super::worlds::RobotWorld;
use crate::fidelity::{self as style, ClassifierSteps, StyleFidelity};

/// Frames per mini-batch of the style classifier.
const BATCH: usize = 32;

/// The classifier's training for a run.
pub fn sizes(settings: &DemoSettings) -> ClassifierSteps {
    ClassifierSteps {
        steps: settings.style_classifier_steps,
        batch: BATCH,
        seed: settings.seed ^ style::CLASSIFIER_STREAM,
    }
}

/// Every painting of the round (`(height, width)`), per robot in `robots`
/// order (its style's).
pub async fn paintings_by_robot(
    operator: &Connection,
    quality: &QualityScores,
    robots: &[(RobotWorld, RobotOutcome)],
    (height, width): (u32, u32),
) -> Result<Vec<Vec<RgbImage>>> {
    let mut styles = cloud::painted_images(operator, quality, height, width).await?;
    robots
        .iter()
        .map(|(w, o)| {
            let k = quality
                .styles
                .iter()
                .position(|s| s.style_robot == o.client_id as i64)
                .with_context(|| format!("the cloud painted nothing in {}'s style", w.name))?;
            Ok(std::mem::take(&mut styles[k]))
        })
        .collect()
}

/// Trains the classifier on reference frames of each robot's environment
/// ([`style::reference_frames`], `environments` in robot order) and
/// classifies each robot's real held-out frames and `painted[k]`, robot k's
/// style; `robots` are (name, data), the data the baselines used.
pub fn measure(
    robots: &[(String, RobotData)],
    environments: &[String],
    painted: &[Vec<RgbImage>],
    policy: &PolicyConfig,
    sizes: ClassifierSteps,
) -> Result<StyleFidelity> {
    let names: Vec<String> = robots.iter().map(|(n, _)| n.clone()).collect();
    let reference = style::reference_frames(
        environments,
        sizes.seed,
        style::REFERENCE_FRAMES_PER_TASK,
        (policy.height as u32, policy.width as u32),
    )?;
    let train: Vec<Vec<&RgbImage>> = reference.iter().map(|f| f.iter().collect()).collect();
    let heldout: Vec<Vec<&RgbImage>> = robots
        .iter()
        .map(|(_, d)| d.heldout.iter().map(|s| &s.rgb).collect())
        .collect();
    style::measure(&names, &train, &heldout, painted, policy, sizes)
}

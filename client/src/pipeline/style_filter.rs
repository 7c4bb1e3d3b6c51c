//! The robot's quality filter (issue "PARL's effect", "a filter that
//! filters"; docs/quality.md): the colours each class takes in its real
//! training frames, and a threshold calibrated on its own paintings of its
//! validation maps. Uploaded with the dataset statistics; the cloud keeps a
//! painting in this robot's style only when it scores at least the
//! threshold. Both are aggregates: no frame leaves the robot.

use parl_dat::class_colours::{CALIBRATION_QUANTILE, ClassColours, StyleFilter};
use parl_dat::encoding::planar_from_rgb8;
use parl_dat::generator::Generator;
use parl_sim::dataset::Sample;

use crate::pipeline::data::{DataError, RobotData};
use crate::pipeline::labeller::paint_own;

/// Samples of `h`×`w` with a semantic map.
fn with_maps_at<'a>(
    samples: impl Iterator<Item = &'a Sample>,
    h: usize,
    w: usize,
) -> impl Iterator<Item = &'a Sample> {
    samples.filter(move |s| s.size() == (h as u32, w as u32) && s.semantic.is_some())
}

/// A sample's semantic map (empty without one).
fn classes(s: &Sample) -> &[u8] {
    s.semantic.as_ref().map_or(&[], |m| m.as_raw().as_slice())
}

/// Fits the class colours to the robot's training frames and calibrates the
/// threshold on `generator`'s paintings of its validation maps (E_final ∘
/// H_i: what the cloud paints in this robot's style). `None` when the robot
/// has no validation frame with a map to calibrate on; the cloud then
/// filters its style with D_i's score.
pub fn calibrate(
    generator: &Generator,
    data: &RobotData,
    num_classes: usize,
    h: usize,
    w: usize,
) -> Result<Option<StyleFilter>, DataError> {
    let colours = ClassColours::fit(
        with_maps_at(data.train_with_maps(), h, w)
            .map(|s| (planar_from_rgb8(s.rgb.as_raw()), classes(s))),
    )?;
    // What `paint_own` paints, so its i-th painting is of validation map i.
    let validation: Vec<Sample> = with_maps_at(data.validation.iter(), h, w)
        .filter(|s| s.instance.is_some() && s.torque.is_some())
        .cloned()
        .collect();
    if colours.classes.is_empty() || validation.is_empty() {
        return Ok(None);
    }
    let painted = paint_own(generator, &validation, num_classes, h, w)?;
    let scores = painted
        .iter()
        .zip(&validation)
        .map(|(p, v)| colours.score(&planar_from_rgb8(p.rgb.as_raw()), classes(v)))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Some(StyleFilter::calibrate(
        colours,
        &scores,
        CALIBRATION_QUANTILE,
    )?))
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use parl_sim::frames::{RecordingConfig, record};

    fn samples(seed: u64, n: usize) -> Vec<Sample> {
        let env = parl_sim::environments::by_name("suburb").expect("built-in environment");
        let cfg = RecordingConfig {
            height: 16,
            width: 32,
            ..RecordingConfig::default()
        };
        record(&env, seed, n, cfg)
            .into_iter()
            .map(Sample::from)
            .collect()
    }

    fn data(validation: Vec<Sample>) -> RobotData {
        RobotData {
            source: PathBuf::from("test"),
            train: samples(1, 6),
            maps_only: Vec::new(),
            heldout: Vec::new(),
            validation,
            world_environment: Some("suburb".into()),
        }
    }

    #[test]
    fn the_threshold_is_the_quantile_of_the_robots_own_paintings() -> anyhow::Result<()> {
        let model = parl_dat::Config::tiny();
        let trainer = super::super::generator::new_trainer(&model, 4)?;
        let g = trainer.generator();
        let robot = data(samples(2, 7));
        let filter = calibrate(g, &robot, model.num_classes, 16, 32)?.expect("a filter");
        assert_eq!(filter.calibration_paintings, 7);
        assert_eq!(filter.quantile, CALIBRATION_QUANTILE);
        assert!(filter.check().is_ok());
        // Its threshold is one of the scores of its paintings, as the cloud will score them.
        let painted = paint_own(g, &robot.validation, model.num_classes, 16, 32)?;
        let scores: Vec<f32> = painted
            .iter()
            .zip(&robot.validation)
            .map(|(p, v)| {
                filter
                    .colours
                    .score(&planar_from_rgb8(p.rgb.as_raw()), classes(v))
            })
            .collect::<Result<_, _>>()?;
        assert!(
            scores.contains(&filter.threshold),
            "{scores:?} {}",
            filter.threshold
        );
        assert_eq!(scores.iter().filter(|&&s| filter.keeps(s)).count(), 6);
        // The robot's own frames are in style: they score far above a random painter's.
        let real: f32 = robot
            .validation
            .iter()
            .map(|v| {
                filter
                    .colours
                    .score(&planar_from_rgb8(v.rgb.as_raw()), classes(v))
            })
            .collect::<Result<Vec<_>, _>>()?
            .iter()
            .sum::<f32>()
            / 7.;
        assert!(real > 0.9 && real > filter.threshold, "{real}");

        // No validation frame, no filter; frames at another size do not count.
        assert!(calibrate(g, &data(Vec::new()), model.num_classes, 16, 32)?.is_none());
        assert!(calibrate(g, &robot, model.num_classes, 8, 16)?.is_none());
        Ok(())
    }
}

//! Whose vote counts on a map (design step 7, docs/round.md
//! "POLICY_TRAINING"): a robot's experience of the situation the map shows.
//!
//! The design's point is that peers teach each other situations that are
//! rare in one robot's data. A plain median does the opposite: on a map of a
//! stopped car that only one of three robots ever drove past, the two that
//! never met one vote "keep the lane" and out-vote the one that knows. So a
//! robot's vote on a map weighs 1 + the number of frames of the map's
//! situations in the robot's own MAP_BUNDLE, taking the least familiar one
//! when the map shows two (a curve into which the cloud inserted a car:
//! a robot knows such a scene no better than its rarer half). The count
//! comes from the maps the robot uploaded (bounded by its bundle, counted by
//! the cloud), not from a figure it reports. Among robots of similar
//! experience the weighted median is the median; untagged bundles weigh 1
//! each.

use std::collections::BTreeMap;
use std::ops::RangeInclusive;

use parl_proto::bundle::{BundleIndex, FrameSource};

use crate::domain::LabelWeighting;

/// Cityscapes train ids of vehicles (car, truck, bus, train).
const VEHICLE_CLASSES: RangeInclusive<u8> = 13..=16;

/// The task type of a map into which the cloud inserted a vehicle: the
/// source frame's tag no longer says what the scene is about, and a car in
/// the road is what the robots' `obstacle` frames are (design, "Data").
pub const INSERTED_VEHICLE_TASK: &str = "obstacle";

/// The task types an augmented map shows: its source map's tag, and
/// [`INSERTED_VEHICLE_TASK`] when the cloud inserted a vehicle.
pub fn situations(source: &FrameSource) -> Vec<String> {
    let mut out: Vec<String> = source.task.iter().cloned().collect();
    let vehicle = source
        .inserted
        .iter()
        .any(|i| VEHICLE_CLASSES.contains(&i.class));
    if vehicle && !out.iter().any(|t| t == INSERTED_VEHICLE_TASK) {
        out.push(INSERTED_VEHICLE_TASK.to_owned());
    }
    out
}

/// Every robot's tagged frames per task type, from its MAP_BUNDLE.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Experience {
    weighting: LabelWeighting,
    frames: BTreeMap<i64, BTreeMap<String, u64>>,
}

impl Experience {
    /// Equal weights: every vote weighs 1.
    pub fn equal() -> Self {
        Self {
            weighting: LabelWeighting::Equal,
            frames: BTreeMap::new(),
        }
    }

    /// The experience of robots `(client id, its MAP_BUNDLE's index)`.
    pub fn of_bundles<'a>(
        weighting: LabelWeighting,
        bundles: impl IntoIterator<Item = (i64, &'a BundleIndex)>,
    ) -> Self {
        let mut frames: BTreeMap<i64, BTreeMap<String, u64>> = BTreeMap::new();
        for (robot, index) in bundles {
            let counts = frames.entry(robot).or_default();
            for task in &index.tasks {
                *counts.entry(task.clone()).or_default() += 1;
            }
        }
        Self { weighting, frames }
    }

    /// How the votes are weighed.
    pub fn weighting(&self) -> LabelWeighting {
        self.weighting
    }

    /// Frames of `task` in `robot`'s bundle.
    pub fn frames(&self, robot: i64, task: &str) -> u64 {
        self.frames
            .get(&robot)
            .and_then(|c| c.get(task))
            .copied()
            .unwrap_or(0)
    }

    /// The weight of `robot`'s vote on a map showing `situations`: 1 + its
    /// frames of the least familiar one (1 for a map of none).
    pub fn weight(&self, robot: i64, situations: &[String]) -> u64 {
        match self.weighting() {
            LabelWeighting::Experience => {
                1 + situations
                    .iter()
                    .map(|task| self.frames(robot, task))
                    .min()
                    .unwrap_or(0)
            }
            LabelWeighting::Equal => 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use parl_proto::bundle::{InsertedInstance, Layer, VERSION};

    use super::*;

    fn bundle(tasks: &[&str]) -> BundleIndex {
        BundleIndex {
            version: VERSION,
            layers: vec![Layer::Semantic, Layer::Instance],
            height: 2,
            width: 2,
            frames: (0..tasks.len()).map(|i| format!("f{i}")).collect(),
            source: Vec::new(),
            tasks: tasks.iter().map(|t| (*t).to_owned()).collect(),
        }
    }

    fn source(task: Option<&str>, inserted: &[u8]) -> FrameSource {
        FrameSource {
            robot: 1,
            map: 0,
            frame: "f".into(),
            inserted: inserted
                .iter()
                .map(|&class| InsertedInstance {
                    id: u32::from(class) * 1000,
                    class,
                    pixels: 4,
                })
                .collect(),
            task: task.map(str::to_owned),
        }
    }

    fn tasks(names: &[&str]) -> Vec<String> {
        names.iter().map(|t| (*t).to_owned()).collect()
    }

    #[test]
    fn a_robot_weighs_one_plus_its_frames_of_the_least_familiar_situation() {
        let a = bundle(&["obstacle", "obstacle", "obstacle", "straight"]);
        let b = bundle(&["turn", "turn", "straight"]);
        let e = Experience::of_bundles(LabelWeighting::Experience, [(7, &a), (8, &b)]);
        assert_eq!(e.weight(7, &tasks(&["obstacle"])), 4);
        assert_eq!(e.weight(8, &tasks(&["obstacle"])), 1);
        assert_eq!(e.weight(8, &tasks(&["turn"])), 3);
        assert_eq!(e.weight(7, &tasks(&["straight", "obstacle"])), 2);
        assert_eq!(e.weight(8, &tasks(&["turn", "obstacle"])), 1);
        assert_eq!(
            e.weight(9, &tasks(&["turn"])),
            1,
            "a robot without a bundle"
        );
        assert_eq!(e.weight(7, &[]), 1, "an untagged map");
        let equal = Experience::of_bundles(LabelWeighting::Equal, [(7, &a)]);
        assert_eq!(equal.weight(7, &tasks(&["obstacle"])), 1);
        assert_eq!(Experience::equal().weight(7, &tasks(&["obstacle"])), 1);
    }

    #[test]
    fn an_inserted_vehicle_adds_the_obstacle_situation_and_a_pedestrian_does_not() {
        assert_eq!(situations(&source(Some("turn"), &[])), tasks(&["turn"]));
        assert_eq!(situations(&source(Some("turn"), &[11])), tasks(&["turn"]));
        assert_eq!(
            situations(&source(Some("turn"), &[11, 13])),
            tasks(&["turn", "obstacle"])
        );
        assert_eq!(
            situations(&source(Some("obstacle"), &[13])),
            tasks(&["obstacle"])
        );
        assert_eq!(situations(&source(None, &[13])), tasks(&["obstacle"]));
        assert!(situations(&source(None, &[11])).is_empty());
    }
}

//! Whose vote counts on a map (design step 7, docs/round.md
//! "POLICY_TRAINING"): a robot's experience of the situation the map shows.
//!
//! The design's point is that peers teach each other situations that are
//! rare in one robot's data. A plain median does the opposite: on a map of a
//! stopped car that only one of three robots ever drove past, the two that
//! never met one vote "keep the lane" and out-vote the one that knows. So a
//! robot's vote on a map weighs 1 + the number of frames of the map's task
//! type (its source frame's tag) in the robot's own MAP_BUNDLE. The count
//! comes from the maps the robot uploaded (bounded by its bundle, counted by
//! the cloud), not from a figure it reports. Among robots of similar
//! experience the weighted median is the median; untagged bundles weigh 1
//! each.
//!
//! An inserted vehicle does not make a map an obstacle map: tried, it handed
//! most straight maps to the one robot with obstacle frames, whose votes
//! there were the worst (docs/round.md, "Departures").

use std::collections::BTreeMap;

use parl_proto::bundle::BundleIndex;

use crate::domain::LabelWeighting;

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

    /// Frames of `task` in `robot`'s bundle.
    pub fn frames(&self, robot: i64, task: &str) -> u64 {
        self.frames
            .get(&robot)
            .and_then(|c| c.get(task))
            .copied()
            .unwrap_or(0)
    }

    /// The weight of `robot`'s vote on a map of `task` (1 for an untagged
    /// map).
    pub fn weight(&self, robot: i64, task: Option<&str>) -> u64 {
        match (self.weighting, task) {
            (LabelWeighting::Experience, Some(task)) => 1 + self.frames(robot, task),
            _ => 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use parl_proto::bundle::{Layer, VERSION};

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

    #[test]
    fn a_robot_weighs_one_plus_its_frames_of_the_maps_task() {
        let a = bundle(&["obstacle", "obstacle", "obstacle", "straight"]);
        let b = bundle(&["turn", "turn", "straight"]);
        let e = Experience::of_bundles(LabelWeighting::Experience, [(7, &a), (8, &b)]);
        assert_eq!(e.weight(7, Some("obstacle")), 4);
        assert_eq!(e.weight(8, Some("obstacle")), 1);
        assert_eq!(e.weight(8, Some("turn")), 3);
        assert_eq!(e.weight(9, Some("turn")), 1, "a robot without a bundle");
        assert_eq!(e.weight(7, None), 1, "an untagged map");
        let equal = Experience::of_bundles(LabelWeighting::Equal, [(7, &a)]);
        assert_eq!(equal.weight(7, Some("obstacle")), 1);
        assert_eq!(Experience::equal().weight(7, Some("obstacle")), 1);
    }
}

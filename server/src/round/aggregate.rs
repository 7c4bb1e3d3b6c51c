//! Robust label aggregation (design step 7, docs/round.md "POLICY_TRAINING").
//!
//! The label belongs to the scene, so every robot's answers for one
//! augmented map — whatever styles it labelled it in — are averaged into
//! one vote, weighted by the robot's experience of the map's task type
//! ([`Experience`]; 1 each under equal weighting). Per map: the weighted
//! median m of the votes; inliers are the votes within `bound` of m; the map
//! keeps a label only when it has at least `min_labellers` votes and its
//! inliers hold a strict majority of the weight, and the label is the
//! inliers' weighted mean. With equal weights and three honest labellers
//! that agree within the bound, one arbitrary fourth labeller shifts a
//! label by at most bound/2; with experience weights, a labeller holding
//! less weight than the honest ones together shifts it by less than the
//! bound (the tests check the bound in both cases).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::experience::Experience;
use crate::domain::LabelWeighting;

/// One stored answer, placed on its map.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    /// Augmented map index.
    pub map: usize,
    /// The robot that answered.
    pub robot: i64,
    /// The LABEL item answered.
    pub work_item: i64,
    /// The robot whose style the labelled image was painted in.
    pub style_robot: i64,
    /// Frame within the item's image set.
    pub frame_index: u32,
    /// Torque in [0, 1].
    pub torque: f32,
}

/// The LABEL_SET artifact (JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelSet {
    /// Layout version, 1.
    pub version: u32,
    /// The round.
    pub round: i64,
    /// The AUGMENTED_MAP_SET whose maps are labelled.
    pub map_set: String,
    /// `aggregation_bound` used.
    pub bound: f32,
    /// `min_labellers` used.
    pub min_labellers: u32,
    /// How the votes were weighed (sets stored before it: equal).
    #[serde(default = "equal")]
    pub weighting: LabelWeighting,
    /// Maps that kept a label.
    pub kept: usize,
    /// Maps dropped.
    pub dropped: usize,
    /// One entry per augmented map, by index.
    pub maps: Vec<MapLabel>,
}

/// The aggregate of one map, with its provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapLabel {
    /// Augmented map index.
    pub map: usize,
    /// Its frame name in the map set.
    pub frame: String,
    /// Its source map's task type, when tagged: what its votes were weighed
    /// by, and what a robot rehearsing it counts it as.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub task: Option<String>,
    /// The label, when kept.
    pub label: Option<f32>,
    /// Weighted median of the votes (none without votes).
    pub median: Option<f32>,
    /// Whether the map keeps its label.
    pub kept: bool,
    /// Why it was dropped.
    pub reason: Option<String>,
    /// One vote per robot, by robot id.
    pub votes: Vec<RobotVote>,
}

/// One robot's vote on a map: the mean of its answers for it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotVote {
    /// The robot.
    pub robot: i64,
    /// Its vote.
    pub torque: f32,
    /// What the vote weighs (sets stored before weights: 1).
    #[serde(default = "one")]
    pub weight: u64,
    /// Within the bound of the median.
    pub inlier: bool,
    /// The answers averaged into it.
    pub answers: Vec<AnswerRef>,
}

/// Where one answer came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnswerRef {
    /// The LABEL work item.
    pub work_item: i64,
    /// The style of the image labelled.
    pub style_robot: i64,
    /// Frame within the item's image set.
    pub frame_index: u32,
    /// The torque answered.
    pub torque: f32,
}

fn equal() -> LabelWeighting {
    LabelWeighting::Equal
}

fn one() -> u64 {
    1
}

/// The weighted median of votes sorted by torque: the torque at which the
/// cumulative weight first passes half the total; where it lands exactly on
/// half, the mean of the two torques around it (the plain median for equal
/// weights). Weights are whole numbers, so the comparison is exact.
fn weighted_median(sorted: &[(f32, u64)]) -> Option<f32> {
    let total: u64 = sorted.iter().map(|&(_, w)| w).sum();
    let mut below = 0u64;
    for (i, &(torque, weight)) in sorted.iter().enumerate() {
        below += weight;
        match (2 * below).cmp(&total) {
            std::cmp::Ordering::Greater => return Some(torque),
            std::cmp::Ordering::Equal => {
                let next = sorted.get(i + 1).map_or(torque, |&(t, _)| t);
                return Some((torque + next) / 2.);
            }
            std::cmp::Ordering::Less => {}
        }
    }
    None
}

/// The votes of one map, one per robot (mean of its answers), by robot id.
fn votes_of(answers: &[&Answer], weight: impl Fn(i64) -> u64) -> Vec<RobotVote> {
    let mut by_robot: BTreeMap<i64, Vec<AnswerRef>> = BTreeMap::new();
    for a in answers {
        by_robot.entry(a.robot).or_default().push(AnswerRef {
            work_item: a.work_item,
            style_robot: a.style_robot,
            frame_index: a.frame_index,
            torque: a.torque,
        });
    }
    by_robot
        .into_iter()
        .map(|(robot, answers)| RobotVote {
            robot,
            torque: answers.iter().map(|a| a.torque).sum::<f32>() / answers.len() as f32,
            weight: weight(robot),
            inlier: false,
            answers,
        })
        .collect()
}

/// One augmented map to aggregate: its frame name and task.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MapToLabel {
    /// Frame name in the map set.
    pub frame: String,
    /// Its source map's task type, when tagged.
    pub task: Option<String>,
}

/// Aggregates one map's answers, each robot's vote weighing `weight(robot)`.
pub fn aggregate_map(
    map: usize,
    target: &MapToLabel,
    answers: &[&Answer],
    bound: f32,
    min_labellers: u32,
    weight: &dyn Fn(i64) -> u64,
) -> MapLabel {
    let mut votes = votes_of(answers, weight);
    let mut sorted: Vec<(f32, u64)> = votes.iter().map(|v| (v.torque, v.weight)).collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let outcome = |value: Option<f32>, median, reason| MapLabel {
        map,
        frame: target.frame.clone(),
        task: target.task.clone(),
        label: value,
        median,
        kept: value.is_some(),
        reason,
        votes: Vec::new(),
    };
    let Some(m) = weighted_median(&sorted) else {
        return MapLabel {
            votes,
            ..outcome(None, None, Some("no votes".into()))
        };
    };
    for vote in &mut votes {
        vote.inlier = (vote.torque - m).abs() <= bound;
    }
    let total: u64 = votes.iter().map(|v| v.weight).sum();
    let (inliers, inlier_weight, weighted_sum) =
        votes
            .iter()
            .filter(|v| v.inlier)
            .fold((0usize, 0u64, 0f64), |(n, w, s), v| {
                (
                    n + 1,
                    w + v.weight,
                    s + f64::from(v.torque) * v.weight as f64,
                )
            });
    let reason = if (votes.len() as u32) < min_labellers {
        Some(format!("{} vote(s), {min_labellers} needed", votes.len()))
    } else if 2 * inlier_weight <= total {
        Some(format!(
            "{inliers} inlier vote(s) within {bound} of the median {m:.3} hold {inlier_weight} of \
             {total} weight, no strict majority"
        ))
    } else {
        None
    };
    let value = reason
        .is_none()
        .then(|| (weighted_sum / inlier_weight as f64) as f32);
    MapLabel {
        votes,
        ..outcome(value, Some(m), reason)
    }
}

/// Aggregates every map of a set.
pub fn aggregate(
    maps: &[MapToLabel],
    answers: &[Answer],
    bound: f32,
    min_labellers: u32,
    experience: &Experience,
) -> Vec<MapLabel> {
    let mut by_map: Vec<Vec<&Answer>> = vec![Vec::new(); maps.len()];
    for a in answers {
        if let Some(slot) = by_map.get_mut(a.map) {
            slot.push(a);
        }
    }
    by_map
        .iter()
        .zip(maps)
        .enumerate()
        .map(|(i, (answers, target))| {
            let weight = |robot| experience.weight(robot, target.task.as_deref());
            aggregate_map(i, target, answers, bound, min_labellers, &weight)
        })
        .collect()
}

/// The LABEL_SET of a round.
pub fn label_set(
    round: i64,
    map_set: &str,
    bound: f32,
    min_labellers: u32,
    weighting: LabelWeighting,
    maps: Vec<MapLabel>,
) -> LabelSet {
    let kept = maps.iter().filter(|m| m.kept).count();
    LabelSet {
        version: 1,
        round,
        map_set: map_set.to_owned(),
        bound,
        min_labellers,
        weighting,
        kept,
        dropped: maps.len() - kept,
        maps,
    }
}

#[cfg(test)]
mod tests {
    use parl_proto::bundle::{BundleIndex, Layer, VERSION};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    fn answer(robot: i64, style_robot: i64, torque: f32) -> Answer {
        Answer {
            map: 0,
            robot,
            work_item: 10 + style_robot,
            style_robot,
            frame_index: 0,
            torque,
        }
    }

    fn target(situation: Option<&str>) -> MapToLabel {
        MapToLabel {
            frame: "f".into(),
            task: situation.map(str::to_owned),
        }
    }

    fn one_map(answers: &[Answer], bound: f32, min: u32) -> MapLabel {
        let refs: Vec<&Answer> = answers.iter().collect();
        aggregate_map(0, &target(None), &refs, bound, min, &|_| 1)
    }

    /// Robot `r` drove `frames[r - 1]` obstacle frames.
    fn obstacle_experience(frames: &[usize]) -> Experience {
        let bundles: Vec<BundleIndex> = frames
            .iter()
            .map(|&n| BundleIndex {
                version: VERSION,
                layers: vec![Layer::Semantic, Layer::Instance],
                height: 2,
                width: 2,
                frames: (0..n + 1).map(|i| format!("f{i}")).collect(),
                source: Vec::new(),
                tasks: (0..n)
                    .map(|_| "obstacle".to_owned())
                    .chain(["straight".to_owned()])
                    .collect(),
            })
            .collect();
        Experience::of_bundles(
            LabelWeighting::Experience,
            bundles.iter().enumerate().map(|(i, b)| (i as i64 + 1, b)),
        )
    }

    fn obstacle_map(answers: &[Answer], experience: &Experience) -> MapLabel {
        let refs: Vec<&Answer> = answers.iter().collect();
        let obstacle = target(Some("obstacle"));
        let weight = |robot| experience.weight(robot, obstacle.task.as_deref());
        aggregate_map(0, &obstacle, &refs, 0.1, 2, &weight)
    }

    #[test]
    fn the_robot_that_drove_a_situation_labels_it_against_peers_that_never_did() {
        // Downtown (robot 1) passed 190 stopped cars and steers out; suburb
        // and mountain never met one and keep their lane.
        let votes = [answer(1, 1, 0.9), answer(2, 2, 0.5), answer(3, 3, 0.52)];
        let experience = obstacle_experience(&[190, 0, 2]);
        let map = obstacle_map(&votes, &experience);
        assert!(map.kept, "{:?}", map.reason);
        assert_eq!(map.label, Some(0.9));
        assert_eq!(map.task.as_deref(), Some("obstacle"));
        assert_eq!(
            map.votes.iter().map(|v| v.weight).collect::<Vec<_>>(),
            vec![191, 1, 3]
        );
        // The median the same votes get with equal weights: the two that
        // never saw a stopped car decide.
        let equal = one_map(&votes, 0.1, 2);
        assert!((equal.label.expect("kept") - 0.51).abs() < 1e-6);
        // On a straight map their experience is alike and the median rules.
        let refs: Vec<&Answer> = votes.iter().collect();
        let straight = target(Some("straight"));
        let weight = |robot| experience.weight(robot, straight.task.as_deref());
        let straight = aggregate_map(0, &straight, &refs, 0.1, 2, &weight);
        assert!((straight.label.expect("kept") - 0.51).abs() < 1e-6);
    }

    #[test]
    fn experienced_camps_of_equal_weight_drop_the_map() {
        let votes = [answer(1, 1, 0.2), answer(2, 2, 0.8), answer(3, 3, 0.5)];
        let map = obstacle_map(&votes, &obstacle_experience(&[40, 40, 0]));
        assert_eq!(map.median, Some(0.5));
        assert!(!map.kept);
        assert!(
            map.reason
                .as_deref()
                .is_some_and(|r| r.contains("1 of 83 weight"))
        );
    }

    /// Three honest labellers within 0.9 of the bound of a random truth
    /// (clear of rounding), then a fourth anywhere, at the extremes, or just
    /// inside the bound: the label moves by at most the bound.
    fn a_rogue_moves_the_label_by_at_most_the_bound(
        rng: &mut ChaCha8Rng,
        draw: usize,
        target: &MapToLabel,
        weight: &dyn Fn(i64) -> u64,
    ) {
        let bound = rng.random_range(0.02f32..0.3);
        let truth = rng.random_range(0f32..1.);
        let honest: Vec<Answer> = (1..=3)
            .map(|r| {
                let noise = rng.random_range(-bound * 0.45..=bound * 0.45);
                answer(r, r, (truth + noise).clamp(0., 1.))
            })
            .collect();
        let refs: Vec<&Answer> = honest.iter().collect();
        let without = aggregate_map(0, target, &refs, bound, 2, weight);
        let honest_label = without
            .label
            .expect("agreeing honest labellers keep the map");
        let rogue = match draw % 3 {
            0 => rng.random_range(0f32..=1.),
            1 => [0., 1.][draw % 2],
            _ => (without.median.expect("median") + bound * 0.999).clamp(0., 1.),
        };
        let mut all = honest.clone();
        all.push(answer(4, 4, rogue));
        let refs: Vec<&Answer> = all.iter().collect();
        let with = aggregate_map(0, target, &refs, bound, 2, weight);
        let label = with.label.expect("the honest weight is a majority");
        assert!(
            (label - honest_label).abs() <= bound + 1e-5,
            "draw {draw}: label {label} vs honest {honest_label}, bound {bound}, rogue {rogue}, \
             weights {:?}",
            (1..=4).map(weight).collect::<Vec<_>>()
        );
    }

    #[test]
    fn one_arbitrary_labeller_among_three_honest_ones_moves_a_label_by_at_most_the_bound() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for draw in 0..5000 {
            a_rogue_moves_the_label_by_at_most_the_bound(&mut rng, draw, &target(None), &|_| 1);
        }
    }

    #[test]
    fn a_labeller_lighter_than_the_honest_ones_together_moves_a_label_by_at_most_the_bound() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for draw in 0..5000 {
            let honest_frames: Vec<usize> = (0..3).map(|_| rng.random_range(0..300)).collect();
            let honest_weight: usize = honest_frames.iter().map(|n| n + 1).sum();
            // The rogue's experience: anything lighter than the honest ones together.
            let mut frames = honest_frames;
            frames.push(rng.random_range(0..honest_weight - 1));
            let experience = obstacle_experience(&frames);
            let obstacle = target(Some("obstacle"));
            let weight = |robot| experience.weight(robot, obstacle.task.as_deref());
            a_rogue_moves_the_label_by_at_most_the_bound(&mut rng, draw, &obstacle, &weight);
        }
    }

    #[test]
    fn weighted_median_is_the_median_for_equal_weights() {
        assert_eq!(weighted_median(&[]), None);
        assert_eq!(weighted_median(&[(0.3, 1)]), Some(0.3));
        assert_eq!(weighted_median(&[(0.2, 1), (0.4, 1), (0.9, 1)]), Some(0.4));
        assert_eq!(weighted_median(&[(0.2, 1), (0.4, 1)]), Some(0.3));
        assert_eq!(weighted_median(&[(0.2, 1), (0.4, 1), (0.9, 3)]), Some(0.9));
        assert_eq!(weighted_median(&[(0.2, 2), (0.4, 1), (0.9, 1)]), Some(0.3));
    }

    #[test]
    fn labellers_that_disagree_drop_the_map() {
        let spread = one_map(
            &[answer(1, 1, 0.1), answer(2, 2, 0.5), answer(3, 3, 0.9)],
            0.1,
            2,
        );
        assert!(!spread.kept);
        assert_eq!(spread.label, None);
        assert!(
            spread
                .reason
                .as_deref()
                .is_some_and(|r| r.contains("1 inlier vote(s)"))
        );
        // Two camps of two: each camp's votes are within the bound of each
        // other but the median sits between the camps.
        let split = one_map(
            &[
                answer(1, 1, 0.2),
                answer(2, 2, 0.25),
                answer(3, 3, 0.7),
                answer(4, 4, 0.75),
            ],
            0.1,
            2,
        );
        assert!(!split.kept);
        // Two of three agreeing keep it, with the mean of the two.
        let kept = one_map(
            &[answer(1, 1, 0.4), answer(2, 2, 0.44), answer(3, 3, 0.9)],
            0.1,
            2,
        );
        assert!(kept.kept);
        assert!((kept.label.expect("label") - 0.42).abs() < 1e-6);
        assert!(!kept.votes[2].inlier);
        // A lone labeller is not enough.
        assert!(!one_map(&[answer(1, 1, 0.5)], 0.1, 2).kept);
        assert!(one_map(&[answer(1, 1, 0.5)], 0.1, 1).kept);
    }

    #[test]
    fn one_robots_answers_in_two_styles_are_one_vote() {
        // Robot 1 labelled the map in styles 1 and 2 (a reassigned task):
        // counted twice it would outvote robot 3.
        let map = one_map(
            &[answer(1, 1, 0.2), answer(1, 2, 0.2), answer(3, 3, 0.8)],
            0.1,
            1,
        );
        assert_eq!(map.votes.len(), 2);
        assert_eq!(map.votes[0].answers.len(), 2);
        assert!((map.median.expect("median") - 0.5).abs() < 1e-6);
        assert!(!map.kept);
        // Its two answers are averaged.
        let map = one_map(&[answer(1, 1, 0.4), answer(1, 2, 0.5)], 0.1, 1);
        assert!((map.label.expect("label") - 0.45).abs() < 1e-6);
    }

    #[test]
    fn answers_land_on_their_maps_and_the_set_counts_kept_and_dropped() {
        let frames = ["a".to_owned(), "b".to_owned()];
        let mut answers = vec![answer(1, 1, 0.5), answer(2, 2, 0.52)];
        answers.push(Answer {
            map: 1,
            ..answer(1, 1, 0.1)
        });
        let maps: Vec<MapToLabel> = frames
            .iter()
            .map(|f| MapToLabel {
                frame: f.clone(),
                ..MapToLabel::default()
            })
            .collect();
        let maps = aggregate(&maps, &answers, 0.1, 2, &Experience::equal());
        let set = label_set(1, "m", 0.1, 2, LabelWeighting::Equal, maps);
        assert_eq!((set.kept, set.dropped), (1, 1));
        assert_eq!(set.maps[1].frame, "b");
        assert_eq!(set.maps[1].votes.len(), 1);
    }
}

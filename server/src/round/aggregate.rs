//! Robust label aggregation (design step 7, docs/round.md "POLICY_TRAINING").
//!
//! The label belongs to the scene, so every robot's answers for one
//! augmented map — whatever styles it labelled it in — are averaged into
//! one vote. Per map: the median m of the votes; inliers are the votes
//! within `bound` of m; the map keeps a label only when its inliers are a
//! strict majority of its votes and at least `min_labellers`, and the label
//! is the inliers' mean. With three honest labellers that agree within the
//! bound, one arbitrary fourth labeller shifts a label by at most bound/2.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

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
    /// The label, when kept.
    pub label: Option<f32>,
    /// Median of the votes (none without votes).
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

fn median(sorted: &[f32]) -> Option<f32> {
    let n = sorted.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(sorted[n / 2]),
        _ => Some((sorted[n / 2 - 1] + sorted[n / 2]) / 2.),
    }
}

/// The votes of one map, one per robot (mean of its answers), by robot id.
fn votes_of(answers: &[&Answer]) -> Vec<RobotVote> {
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
            inlier: false,
            answers,
        })
        .collect()
}

/// Aggregates one map's answers.
pub fn aggregate_map(
    map: usize,
    frame: String,
    answers: &[&Answer],
    bound: f32,
    min_labellers: u32,
) -> MapLabel {
    let mut votes = votes_of(answers);
    let mut sorted: Vec<f32> = votes.iter().map(|v| v.torque).collect();
    sorted.sort_by(f32::total_cmp);
    let Some(m) = median(&sorted) else {
        return MapLabel {
            map,
            frame,
            label: None,
            median: None,
            kept: false,
            reason: Some("no votes".into()),
            votes,
        };
    };
    for vote in &mut votes {
        vote.inlier = (vote.torque - m).abs() <= bound;
    }
    let inliers: Vec<f32> = votes
        .iter()
        .filter(|v| v.inlier)
        .map(|v| v.torque)
        .collect();
    let reason = if (inliers.len() as u32) < min_labellers {
        Some(format!(
            "{} inlier vote(s) within {bound} of the median {m:.3}, {min_labellers} needed",
            inliers.len()
        ))
    } else if 2 * inliers.len() <= votes.len() {
        Some(format!(
            "{} inliers of {} votes are no strict majority",
            inliers.len(),
            votes.len()
        ))
    } else {
        None
    };
    let label = reason
        .is_none()
        .then(|| inliers.iter().sum::<f32>() / inliers.len() as f32);
    MapLabel {
        map,
        frame,
        label,
        median: Some(m),
        kept: label.is_some(),
        reason,
        votes,
    }
}

/// Aggregates every map of a set (`frames` = the set's frame names).
pub fn aggregate(
    frames: &[String],
    answers: &[Answer],
    bound: f32,
    min_labellers: u32,
) -> Vec<MapLabel> {
    let mut by_map: Vec<Vec<&Answer>> = vec![Vec::new(); frames.len()];
    for a in answers {
        if let Some(slot) = by_map.get_mut(a.map) {
            slot.push(a);
        }
    }
    by_map
        .iter()
        .enumerate()
        .map(|(map, answers)| {
            aggregate_map(map, frames[map].clone(), answers, bound, min_labellers)
        })
        .collect()
}

/// The LABEL_SET of a round.
pub fn label_set(
    round: i64,
    map_set: &str,
    bound: f32,
    min_labellers: u32,
    maps: Vec<MapLabel>,
) -> LabelSet {
    let kept = maps.iter().filter(|m| m.kept).count();
    LabelSet {
        version: 1,
        round,
        map_set: map_set.to_owned(),
        bound,
        min_labellers,
        kept,
        dropped: maps.len() - kept,
        maps,
    }
}

#[cfg(test)]
mod tests {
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

    fn one_map(answers: &[Answer], bound: f32, min: u32) -> MapLabel {
        let refs: Vec<&Answer> = answers.iter().collect();
        aggregate_map(0, "f".into(), &refs, bound, min)
    }

    #[test]
    fn one_arbitrary_labeller_among_three_honest_ones_moves_a_label_by_at_most_the_bound() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for draw in 0..5000 {
            let bound = rng.random_range(0.02f32..0.3);
            let truth = rng.random_range(0f32..1.);
            let honest: Vec<Answer> = (1..=3)
                .map(|r| {
                    // Honest answers agree within 0.9 of the bound (clear of rounding).
                    let noise = rng.random_range(-bound * 0.45..=bound * 0.45);
                    answer(r, r, (truth + noise).clamp(0., 1.))
                })
                .collect();
            let without = one_map(&honest, bound, 2);
            let honest_label = without
                .label
                .expect("three agreeing honest labellers keep the map");
            // The fourth labeller: anywhere, at the extremes, or just inside the bound.
            let rogue = match draw % 3 {
                0 => rng.random_range(0f32..=1.),
                1 => [0., 1.][draw % 2],
                _ => (without.median.expect("median") + bound * 0.999).clamp(0., 1.),
            };
            let mut all = honest.clone();
            all.push(answer(4, 4, rogue));
            let with = one_map(&all, bound, 2);
            let label = with
                .label
                .expect("three honest inliers of four votes keep the map");
            assert!(
                (label - honest_label).abs() <= bound + 1e-6,
                "draw {draw}: label {label} vs honest {honest_label}, bound {bound}, rogue {rogue}"
            );
        }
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
                .is_some_and(|r| r.contains("1 inlier"))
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
        let frames = vec!["a".to_owned(), "b".to_owned()];
        let mut answers = vec![answer(1, 1, 0.5), answer(2, 2, 0.52)];
        answers.push(Answer {
            map: 1,
            ..answer(1, 1, 0.1)
        });
        let maps = aggregate(&frames, &answers, 0.1, 2);
        let set = label_set(1, "m", 0.1, 2, maps);
        assert_eq!((set.kept, set.dropped), (1, 1));
        assert_eq!(set.maps[1].frame, "b");
        assert_eq!(set.maps[1].votes.len(), 1);
    }
}

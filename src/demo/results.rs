//! `results.json`: one run's numbers for programs, in one fixed shape that
//! `parl demo` writes once and `parl experiment` once per round (its spec,
//! with an example: `docs/results-json.md`):
//!
//! ```text
//! {"seed", "commit", "wall_s",
//!  "robots": {NAME: {"rare": [task types],
//!                    "policies": {POLICY: {TASK: {"mae", "error_rate",
//!                                                 "closed_loop_failure_rate",
//!                                                 "closed_loop_episodes"}}}}}}
//! ```
//!
//! POLICY is `expert`, `local_il`, `assisted`, `parl` or `centralised_il`;
//! TASK is `turn`, `obstacle`, `straight` or `all`. Rates are shares in
//! [0, 1]; `error_rate` is the share of held-out frames with |torque error|
//! above the threshold (0.1). A value that was not measured (no closed loop
//! without world data, a task type the held-out split lacks) is `null`, so
//! every key is always there. The numbers are the ones `report.md` prints,
//! unrounded.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use parl_client::pipeline::RobotOutcome;
use parl_client::pipeline::evaluation::{ClosedLoopScores, OfflineReport};
use parl_sim::world::Task;
use serde::{Deserialize, Serialize};

use super::baselines::{Centralised, RobotReference};
use super::worlds::RobotWorld;

/// The git commit the binary was built from (`build.rs`: 12 hex digits,
/// `-dirty` for uncommitted changes, `unknown` without git).
pub const BUILD_COMMIT: &str = env!("PARL_BUILD_COMMIT");

/// The file's name in a report directory.
pub const FILE: &str = "results.json";

/// One run (a demo, or one round of an experiment).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunResults {
    /// The master seed.
    pub seed: u64,
    /// [`BUILD_COMMIT`] of the binary that ran it.
    pub commit: String,
    /// Wall-clock seconds of the run.
    pub wall_s: f64,
    /// Per robot, by name.
    pub robots: BTreeMap<String, RobotResults>,
    /// How often a style classifier trained on real frames takes each
    /// robot's real held-out frames and the cloud's paintings in its style
    /// for that robot, by name (`null`: not measured).
    pub style_fidelity: Option<BTreeMap<String, StyleResults>>,
}

/// One robot's style fidelity, shares in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StyleResults {
    /// Its real held-out frames recognised as its own.
    pub real_recognised: f32,
    /// Paintings in its style recognised as its own.
    pub painted_recognised: f32,
    /// Paintings classified.
    pub paintings: usize,
}

impl StyleResults {
    /// Every robot's entry of a measurement.
    pub fn of(fidelity: &crate::fidelity::StyleFidelity) -> BTreeMap<String, Self> {
        fidelity
            .robots
            .iter()
            .map(|r| {
                (
                    r.robot.clone(),
                    Self {
                        real_recognised: r.real_recognised,
                        painted_recognised: r.painted_recognised,
                        paintings: r.painted,
                    },
                )
            })
            .collect()
    }
}

/// One robot's numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotResults {
    /// Task types rare in its environment's own recording, which PARL's
    /// peers are meant to make up for (empty for a user's dataset).
    pub rare: Vec<Task>,
    /// Every policy's scores on its held-out split and in its environment.
    pub policies: Policies,
}

/// The policies compared, each always present.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Policies {
    /// The demonstrator whose torques label the frames (offline 0 by
    /// construction; its closed loop shows how hard the scenarios are).
    pub expert: PolicyResults,
    /// The robot's own PilotNet on its own frames.
    pub local_il: PolicyResults,
    /// The cloud's assisted policy before the robot fine-tunes it.
    pub assisted: PolicyResults,
    /// PARL: the assisted policy fine-tuned on the robot's frames.
    pub parl: PolicyResults,
    /// One PilotNet on every robot's raw frames pooled (the
    /// privacy-violating upper reference).
    pub centralised_il: PolicyResults,
}

/// One policy's scores per task type and over all.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyResults {
    /// Turn frames and scenarios.
    pub turn: Scores,
    /// Obstacle frames and scenarios.
    pub obstacle: Scores,
    /// Straight-road frames and scenarios.
    pub straight: Scores,
    /// Every held-out frame and every episode.
    pub all: Scores,
}

/// One cell of the comparison; `None` (`null`) where unmeasured.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scores {
    /// Mean |predicted − recorded torque| on the held-out frames.
    pub mae: Option<f32>,
    /// Share of those frames with |torque error| above the threshold.
    pub error_rate: Option<f32>,
    /// Share of closed-loop episodes that failed (lane departure,
    /// collision, timeout).
    pub closed_loop_failure_rate: Option<f32>,
    /// Episodes behind that rate.
    pub closed_loop_episodes: Option<usize>,
}

impl PolicyResults {
    /// The scores of one policy from its offline report and closed-loop
    /// scores, either of which may be missing.
    pub fn of(offline: Option<&OfflineReport>, closed_loop: Option<&ClosedLoopScores>) -> Self {
        let task = |task: Task| {
            let o = offline.and_then(|o| o.per_task.get(task.as_str()));
            let rate = closed_loop.and_then(|c| c.failure_rate.get(task.as_str()));
            Scores {
                mae: o.map(|s| s.mae),
                error_rate: o.map(|s| s.error_rate),
                closed_loop_failure_rate: rate.copied(),
                closed_loop_episodes: rate.and(closed_loop).map(|c| c.episodes_per_task),
            }
        };
        // A report of no frames (a robot that left before evaluating)
        // measured nothing.
        let overall = offline.map(|o| &o.overall).filter(|s| s.frames > 0);
        Self {
            turn: task(Task::Turn),
            obstacle: task(Task::Obstacle),
            straight: task(Task::Straight),
            all: Scores {
                mae: overall.map(|s| s.mae),
                error_rate: overall.map(|s| s.error_rate),
                closed_loop_failure_rate: closed_loop.map(|c| c.overall_failure_rate),
                closed_loop_episodes: closed_loop
                    .map(|c| c.episodes_per_task * c.failure_rate.len()),
            },
        }
    }
}

/// Every robot's numbers of a finished round: what the robots measured
/// (`robots`), centralised IL and the references (the expert, the assisted
/// policy in closed loop) measured beside them, matched by robot name.
pub fn collect(
    robots: &[(RobotWorld, RobotOutcome)],
    centralised: &Centralised,
    references: &[RobotReference],
) -> BTreeMap<String, RobotResults> {
    robots
        .iter()
        .map(|(world, o)| {
            let reference = references.iter().find(|r| r.robot == world.name);
            let central = centralised.scores.iter().find(|c| c.robot == world.name);
            let parl = o.parl.as_ref();
            let policies = Policies {
                expert: PolicyResults::of(
                    reference.map(|r| &r.expert_offline),
                    reference.and_then(|r| r.expert_closed_loop.as_ref()),
                ),
                local_il: PolicyResults::of(Some(&o.offline), o.closed_loop.as_ref()),
                assisted: PolicyResults::of(
                    parl.map(|p| &p.assisted_before_fine_tune),
                    reference.and_then(|r| r.assisted_closed_loop.as_ref()),
                ),
                parl: PolicyResults::of(
                    parl.map(|p| &p.offline),
                    parl.and_then(|p| p.closed_loop.as_ref()),
                ),
                centralised_il: PolicyResults::of(
                    central.map(|c| &c.offline),
                    central.and_then(|c| c.closed_loop.as_ref()),
                ),
            };
            let rare = reference.map_or_else(Vec::new, |r| r.rare.clone());
            (world.name.clone(), RobotResults { rare, policies })
        })
        .collect()
}

/// Writes `results` to `dir/results.json`.
pub fn write(dir: &Path, results: &RunResults) -> Result<()> {
    let path = dir.join(FILE);
    let body = serde_json::to_vec_pretty(results)?;
    std::fs::write(&path, body).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_client::pipeline::evaluation::OfflineScore;

    fn offline() -> OfflineReport {
        let s = |mae, error_rate| OfflineScore {
            frames: 4,
            mae,
            error_rate,
        };
        OfflineReport {
            threshold: 0.1,
            per_task: [
                ("turn".to_owned(), s(0.2, 0.5)),
                ("straight".into(), s(0.02, 0.0)),
            ]
            .into_iter()
            .collect(),
            overall: OfflineScore {
                frames: 8,
                mae: 0.11,
                error_rate: 0.25,
            },
        }
    }

    fn closed_loop() -> ClosedLoopScores {
        ClosedLoopScores {
            environment: "suburb".into(),
            episodes_per_task: 2,
            failure_rate: Task::ALL
                .iter()
                .zip([0.5, 1.0, 0.0])
                .map(|(t, r)| (t.as_str().to_owned(), r))
                .collect(),
            overall_failure_rate: 0.5,
        }
    }

    #[test]
    fn scores_come_from_the_reports_and_unmeasured_cells_are_null() {
        let cl = closed_loop();
        let p = PolicyResults::of(Some(&offline()), Some(&cl));
        assert_eq!(
            p.turn,
            Scores {
                mae: Some(0.2),
                error_rate: Some(0.5),
                closed_loop_failure_rate: Some(0.5),
                closed_loop_episodes: Some(2),
            }
        );
        assert_eq!((p.obstacle.mae, p.obstacle.error_rate), (None, None));
        assert_eq!(p.obstacle.closed_loop_failure_rate, Some(1.0));
        assert_eq!(p.all.mae, Some(0.11));
        assert_eq!(p.all.closed_loop_episodes, Some(6), "3 task types × 2");
        let offline_only = PolicyResults::of(Some(&offline()), None);
        assert_eq!(offline_only.all.closed_loop_failure_rate, None);
        assert_eq!(offline_only.turn.closed_loop_episodes, None);
        assert_eq!(PolicyResults::of(None, None).all, Scores::default());
        let empty = parl_client::pipeline::evaluation::empty_report();
        assert_eq!(PolicyResults::of(Some(&empty), None).all.mae, None);
    }

    #[test]
    fn the_file_has_every_key_and_reads_back() -> Result<()> {
        let p = PolicyResults::of(Some(&offline()), None);
        let results = RunResults {
            seed: 3,
            commit: BUILD_COMMIT.to_owned(),
            wall_s: 1.5,
            robots: [(
                "robot-suburb".to_owned(),
                RobotResults {
                    rare: vec![Task::Obstacle],
                    policies: Policies {
                        expert: p.clone(),
                        local_il: p.clone(),
                        assisted: p.clone(),
                        parl: p.clone(),
                        centralised_il: p,
                    },
                },
            )]
            .into_iter()
            .collect(),
            style_fidelity: Some(
                [(
                    "robot-suburb".to_owned(),
                    StyleResults {
                        real_recognised: 1.0,
                        painted_recognised: 0.5,
                        paintings: 8,
                    },
                )]
                .into_iter()
                .collect(),
            ),
        };
        let json = serde_json::to_value(&results)?;
        let robot = &json["robots"]["robot-suburb"];
        assert_eq!(robot["rare"], serde_json::json!(["obstacle"]));
        let cell = &robot["policies"]["centralised_il"]["obstacle"];
        assert!(cell["mae"].is_null() && cell["closed_loop_episodes"].is_null());
        // Sorted: the key order depends on serde_json's features.
        let keys = |v: &serde_json::Value| -> Vec<String> {
            let mut keys: Vec<String> = v
                .as_object()
                .map(|o| o.keys().cloned().collect())
                .unwrap_or_default();
            keys.sort();
            keys
        };
        assert_eq!(
            keys(&json),
            ["commit", "robots", "seed", "style_fidelity", "wall_s"]
        );
        assert_eq!(
            keys(&json["style_fidelity"]["robot-suburb"]),
            ["painted_recognised", "paintings", "real_recognised"]
        );
        assert_eq!(
            keys(&robot["policies"]),
            ["assisted", "centralised_il", "expert", "local_il", "parl"]
        );
        assert_eq!(
            keys(&robot["policies"]["parl"]),
            ["all", "obstacle", "straight", "turn"]
        );
        assert_eq!(
            keys(cell),
            [
                "closed_loop_episodes",
                "closed_loop_failure_rate",
                "error_rate",
                "mae"
            ]
        );
        let back: RunResults = serde_json::from_value(json)?;
        assert_eq!(back, results);
        Ok(())
    }

    #[test]
    fn the_commit_is_stamped() {
        assert!(
            BUILD_COMMIT == "unknown"
                || BUILD_COMMIT
                    .trim_end_matches("-dirty")
                    .chars()
                    .all(|c| c.is_ascii_hexdigit()),
            "{BUILD_COMMIT}"
        );
        assert!(!BUILD_COMMIT.is_empty());
    }
}

//! What one round of an experiment measured: every method's scores on every
//! robot's held-out split. Local IL and PARL are the robots' own
//! measurements (taken in the round, reported by `run_robot`); centralised
//! IL and FedAvg are trained in the experiment process on the same frames.

use std::collections::BTreeMap;

use parl_client::pipeline::RobotOutcome;
use parl_client::pipeline::evaluation::{ClosedLoopScores, OfflineReport};
use serde::Serialize;

use super::fedavg::FedAvgOutcome;
use super::settings::RoundPlan;
use crate::demo::baselines::{Centralised, RobotReference, RobotScore};
use crate::demo::results::RunResults;
use crate::demo::worlds::RobotWorld;

/// The methods every comparison runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Method {
    /// The robot's own PilotNet on its own frames.
    LocalIl,
    /// The cloud's assisted policy before the robot fine-tunes it.
    Assisted,
    /// PARL: the assisted policy fine-tuned on the robot's frames.
    Parl,
    /// FedAvg of the robots' policies (the standard federated baseline).
    FedAvg,
    /// One PilotNet on every robot's raw frames pooled (privacy-violating
    /// upper reference).
    Centralised,
}

impl Method {
    /// Every method, in table order.
    pub const ALL: [Method; 5] = [
        Method::LocalIl,
        Method::Assisted,
        Method::Parl,
        Method::FedAvg,
        Method::Centralised,
    ];

    /// Its name in the report.
    pub fn label(self) -> &'static str {
        match self {
            Method::LocalIl => "local IL",
            Method::Assisted => "assisted (before fine-tuning)",
            Method::Parl => "PARL",
            Method::FedAvg => "FedAvg",
            Method::Centralised => "centralised IL",
        }
    }
}

/// One robot's scores under every method.
#[derive(Debug, Clone, Serialize)]
pub struct RobotResult {
    /// Robot name.
    pub robot: String,
    /// Its environment (or dataset directory name).
    pub environment: String,
    /// Training frames it had.
    pub train_frames: usize,
    /// Offline scores per method.
    pub offline: BTreeMap<Method, OfflineReport>,
    /// Closed-loop scores per method (main rounds, world data).
    pub closed_loop: BTreeMap<Method, ClosedLoopScores>,
    /// Bytes it moved in the round, and FedAvg's equivalent.
    pub communication: Communication,
}

/// Bytes one robot sends and receives: in the PARL round, as `parl-client`
/// recorded every upload and download, and in FedAvg of the same policy,
/// which moves the policy's parameters each way in every one of its rounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Communication {
    /// PARL: every upload of the round.
    pub parl_sent: u64,
    /// PARL: every download of the round.
    pub parl_received: u64,
    /// FedAvg, each way: its rounds × the robot's LOCAL_POLICY upload
    /// (`None`: the robot uploaded no local policy).
    pub fedavg_each_way: Option<u64>,
}

impl Communication {
    /// A robot's transfers in the round and FedAvg's rounds.
    pub fn of(outcome: &RobotOutcome, fedavg_rounds: usize) -> Self {
        let total = |t: &[parl_client::pipeline::Transfer]| t.iter().map(|t| t.size).sum();
        Self {
            parl_sent: total(&outcome.uploads),
            parl_received: total(&outcome.downloads),
            fedavg_each_way: outcome
                .uploads
                .iter()
                .find(|u| u.kind == "ARTIFACT_KIND_LOCAL_POLICY")
                .map(|u| u.size * fedavg_rounds as u64),
        }
    }
}

impl RobotResult {
    /// The overall held-out MAE of `method`.
    pub fn mae(&self, method: Method) -> Option<f64> {
        self.offline.get(&method).map(|o| f64::from(o.overall.mae))
    }
}

/// Wall time of one round, seconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct RoundSeconds {
    /// Worlds recorded (or data loaded).
    pub data: f64,
    /// The PARL round, OPEN to CLOSED (local IL and PARL included).
    pub round: f64,
    /// Centralised IL and FedAvg.
    pub baselines: f64,
    /// The augmentation study (comparison 1; main rounds only, else 0).
    pub augmentation: f64,
    /// The references: the expert, and the assisted policy in closed loop
    /// (main rounds only).
    pub references: f64,
    /// The whole round, the parts above and the bookkeeping between them
    /// (its `results.wall_s`).
    pub total: f64,
}

/// One round of the experiment.
#[derive(Debug, Clone, Serialize)]
pub struct RoundResult {
    /// The master seed.
    pub seed: u64,
    /// Its fleet and size.
    pub plan: RoundPlan,
    /// Per robot, in fleet order.
    pub robots: Vec<RobotResult>,
    /// Wall time.
    pub seconds: RoundSeconds,
    /// Comparison 1, measured on this round's artifacts (main rounds only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub augmentation: Option<super::augmentation::AugmentationStudy>,
    /// The round's numbers in the shape of `parl demo`'s `results.json`
    /// (also the round directory's `results.json`).
    pub results: RunResults,
}

impl RoundResult {
    /// Mean over the robots of the overall MAE of `method` (`None` when a
    /// robot lacks it).
    pub fn fleet_mae(&self, method: Method) -> Option<f64> {
        let v: Option<Vec<f64>> = self.robots.iter().map(|r| r.mae(method)).collect();
        let v = v?;
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }
}

fn score_of<'a>(scores: &'a [RobotScore], robot: &str) -> Option<&'a RobotScore> {
    scores.iter().find(|s| s.robot == robot)
}

/// Gathers every method's scores of a finished round (the assisted
/// policy's closed loop from `references`).
pub fn collect(
    robots: &[(RobotWorld, RobotOutcome)],
    centralised: &Centralised,
    fedavg: &FedAvgOutcome,
    references: &[RobotReference],
) -> Vec<RobotResult> {
    robots
        .iter()
        .map(|(world, o)| {
            let mut offline = BTreeMap::new();
            let mut closed_loop = BTreeMap::new();
            offline.insert(Method::LocalIl, o.offline.clone());
            if let Some(cl) = &o.closed_loop {
                closed_loop.insert(Method::LocalIl, cl.clone());
            }
            if let Some(cl) = references
                .iter()
                .find(|r| r.robot == world.name)
                .and_then(|r| r.assisted_closed_loop.as_ref())
            {
                closed_loop.insert(Method::Assisted, cl.clone());
            }
            if let Some(p) = &o.parl {
                offline.insert(Method::Assisted, p.assisted_before_fine_tune.clone());
                offline.insert(Method::Parl, p.offline.clone());
                if let Some(cl) = &p.closed_loop {
                    closed_loop.insert(Method::Parl, cl.clone());
                }
            }
            for (method, scores) in [
                (Method::FedAvg, &fedavg.scores),
                (Method::Centralised, &centralised.scores),
            ] {
                if let Some(s) = score_of(scores, &world.name) {
                    offline.insert(method, s.offline.clone());
                    if let Some(cl) = &s.closed_loop {
                        closed_loop.insert(method, cl.clone());
                    }
                }
            }
            RobotResult {
                robot: world.name.clone(),
                environment: world.environment.clone(),
                train_frames: o.train_frames,
                offline,
                closed_loop,
                communication: Communication::of(o, fedavg.rounds),
            }
        })
        .collect()
}

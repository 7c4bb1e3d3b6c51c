//! The report's result tables. Every one has a row per method and seed
//! (the single run's value) and a `mean ± 95 % CI` row per method over the
//! seeds, so a reader sees both the spread and the runs behind it; two
//! methods are compared by their paired difference on the same seeds.

use std::fmt::Write as _;

use parl_sim::world::Task;

use super::Experiment;
use super::results::{Method, RobotResult, RoundResult};
use super::stats::{self, MeanStd, Paired};

/// The seed column's text of the summary rows.
pub const MEAN_ROW: &str = "mean ± 95 % CI";

/// A measured quantity: how its values print.
#[derive(Debug, Clone, Copy)]
pub struct Unit {
    /// Printed value = value × scale (100 for percentages).
    pub scale: f64,
    /// Decimals.
    pub digits: usize,
}

/// Torque MAE, 4 decimals.
pub const MAE: Unit = Unit {
    scale: 1.0,
    digits: 4,
};
/// A rate in [0, 1] printed as a percentage.
pub const PERCENT: Unit = Unit {
    scale: 100.0,
    digits: 1,
};

/// One column's paired comparison of two methods.
#[derive(Debug, Clone, PartialEq)]
pub struct ColumnComparison {
    /// The column.
    pub column: String,
    /// The method's `mean ± 95 % CI`.
    pub ours: String,
    /// The rival's.
    pub theirs: String,
    /// Method − rival over the seeds where both were measured.
    pub paired: Paired,
}

/// A method × seed table: `value(method, seed, column)`.
#[derive(Debug)]
pub struct MethodTable {
    /// Column headers after `method | seed`.
    pub columns: Vec<String>,
    /// Rows' methods.
    pub methods: Vec<Method>,
    /// Rows' seeds.
    pub seeds: Vec<u64>,
    /// `values[m][s][c]`.
    pub values: Vec<Vec<Vec<Option<f64>>>>,
    /// How values print.
    pub unit: Unit,
}

impl MethodTable {
    /// Fills a table from `value(method, seed, column index)`.
    pub fn build(
        columns: Vec<String>,
        methods: &[Method],
        seeds: &[u64],
        unit: Unit,
        value: impl Fn(Method, u64, usize) -> Option<f64>,
    ) -> Self {
        let values = methods
            .iter()
            .map(|&m| {
                seeds
                    .iter()
                    .map(|&s| (0..columns.len()).map(|c| value(m, s, c)).collect())
                    .collect()
            })
            .collect();
        Self {
            columns,
            methods: methods.to_vec(),
            seeds: seeds.to_vec(),
            values,
            unit,
        }
    }

    /// Mean, spread and 95 % CI over seeds of `method` in column `c`.
    pub fn summary(&self, method: Method, c: usize) -> Option<MeanStd> {
        let m = self.methods.iter().position(|&x| x == method)?;
        MeanStd::of(self.values[m].iter().filter_map(|row| row[c]))
    }

    /// The Markdown table.
    pub fn markdown(&self) -> String {
        let mut t = String::from("| method | seed |");
        for c in &self.columns {
            let _ = write!(t, " {c} |");
        }
        t.push_str("\n|---|---|");
        t.push_str(&"---:|".repeat(self.columns.len()));
        t.push('\n');
        let Unit { scale, digits } = self.unit;
        for (m, method) in self.methods.iter().enumerate() {
            for (s, seed) in self.seeds.iter().enumerate() {
                let _ = write!(t, "| {} | {seed} |", method.label());
                for v in &self.values[m][s] {
                    let _ = write!(t, " {} |", stats::value(*v, scale, digits));
                }
                t.push('\n');
            }
            let _ = write!(t, "| **{}** | {MEAN_ROW} |", method.label());
            for c in 0..self.columns.len() {
                let _ = write!(
                    t,
                    " {} |",
                    stats::cell(self.summary(*method, c), scale, digits)
                );
            }
            t.push('\n');
        }
        t
    }

    /// `method` − `rival` in column `c`, paired by seed.
    pub fn paired(&self, method: Method, rival: Method, c: usize) -> Option<Paired> {
        let m = self.methods.iter().position(|&x| x == method)?;
        let r = self.methods.iter().position(|&x| x == rival)?;
        Paired::of(
            self.values[m]
                .iter()
                .zip(&self.values[r])
                .filter_map(|(a, b)| Some((a[c]?, b[c]?))),
        )
    }

    /// Every column where both methods were measured on a common seed,
    /// `method` against `rival`.
    pub fn compare(&self, method: Method, rival: Method) -> Vec<ColumnComparison> {
        let Unit { scale, digits } = self.unit;
        (0..self.columns.len())
            .filter_map(|c| {
                Some(ColumnComparison {
                    column: self.columns[c].clone(),
                    ours: self.summary(method, c)?.format(scale, digits),
                    theirs: self.summary(rival, c)?.format(scale, digits),
                    paired: self.paired(method, rival, c)?,
                })
            })
            .collect()
    }
}

/// Seeds with at least one finished round, in run order.
pub fn seeds(exp: &Experiment) -> Vec<u64> {
    let mut seeds = Vec::new();
    for r in &exp.rounds {
        if !seeds.contains(&r.seed) {
            seeds.push(r.seed);
        }
    }
    seeds
}

fn find(exp: &Experiment, seed: u64, fleet: usize, frames: usize) -> Option<&RoundResult> {
    exp.rounds
        .iter()
        .find(|r| r.seed == seed && r.plan.fleet == fleet && r.plan.frames == frames)
}

/// The main round of `seed`.
pub fn main_round(exp: &Experiment, seed: u64) -> Option<&RoundResult> {
    find(exp, seed, exp.settings.main_fleet, exp.settings.main_frames)
}

/// Robot names and environments of the main rounds (robot order is the
/// same for every seed).
pub fn main_robots(exp: &Experiment) -> Vec<(String, String)> {
    seeds(exp)
        .first()
        .and_then(|&s| main_round(exp, s))
        .map(|r| {
            r.robots
                .iter()
                .map(|x| (x.robot.clone(), x.environment.clone()))
                .collect()
        })
        .unwrap_or_default()
}

/// Task columns: the three task types and "all".
fn tasks() -> Vec<&'static str> {
    Task::ALL
        .iter()
        .map(|t| t.as_str())
        .chain(["all"])
        .collect()
}

/// Columns of comparison 2: each robot's environment × task, then the
/// fleet's mean over robots of the overall rate.
fn per_task_columns(exp: &Experiment) -> Vec<(Option<usize>, &'static str, String)> {
    let mut cols = Vec::new();
    for (k, (_, env)) in main_robots(exp).iter().enumerate() {
        for task in tasks() {
            cols.push((Some(k), task, format!("{env} {task}")));
        }
    }
    cols.push((None, "all", "all robots".into()));
    cols
}

/// A local IL vs PARL table over the main rounds' per-task columns: `rate`
/// gives robot `k`'s rate for a task (or "all") under a method, if measured;
/// the last column is the mean of the robots' "all".
fn per_task_table(
    exp: &Experiment,
    rate: impl Fn(&RobotResult, Method, &str) -> Option<f64>,
) -> MethodTable {
    let cols = per_task_columns(exp);
    MethodTable::build(
        cols.iter().map(|c| c.2.clone()).collect(),
        &[Method::LocalIl, Method::Parl],
        &seeds(exp),
        PERCENT,
        |m, s, c| {
            let round = main_round(exp, s)?;
            let robot_rate = |k: usize, task: &str| rate(round.robots.get(k)?, m, task);
            match cols[c] {
                (Some(k), task, _) => robot_rate(k, task),
                (None, _, _) => mean((0..round.robots.len()).map(|k| robot_rate(k, "all"))),
            }
        },
    )
}

/// Comparison 2a: offline error rate (|torque error| > threshold) per
/// environment and task type, local IL vs PARL.
pub fn offline_error(exp: &Experiment) -> MethodTable {
    per_task_table(exp, |robot, m, task| {
        let o = robot.offline.get(&m)?;
        let score = if task == "all" {
            Some(&o.overall)
        } else {
            o.per_task.get(task)
        };
        score.map(|x| f64::from(x.error_rate))
    })
}

/// Comparison 2b: closed-loop failure rate per environment and task type.
pub fn closed_loop(exp: &Experiment) -> MethodTable {
    per_task_table(exp, |robot, m, task| {
        let cl = robot.closed_loop.get(&m)?;
        if task == "all" {
            Some(f64::from(cl.overall_failure_rate))
        } else {
            cl.failure_rate.get(task).map(|v| f64::from(*v))
        }
    })
}

/// Comparison 3: overall torque MAE per environment, every method.
pub fn mae_per_environment(exp: &Experiment) -> MethodTable {
    let robots = main_robots(exp);
    let mut columns: Vec<String> = robots.iter().map(|(_, e)| e.clone()).collect();
    columns.push("mean".into());
    let n = robots.len();
    MethodTable::build(columns, &Method::ALL, &seeds(exp), MAE, |m, s, c| {
        let round = main_round(exp, s)?;
        if c < n {
            round.robots.get(c)?.mae(m)
        } else {
            round.fleet_mae(m)
        }
    })
}

/// Comparison 4: the fleet's mean MAE per robot data set size.
pub fn scarcity(exp: &Experiment) -> MethodTable {
    let sizes = exp.settings.scarcity_frames.clone();
    MethodTable::build(
        sizes.iter().map(|f| format!("{f} frames")).collect(),
        &Method::ALL,
        &seeds(exp),
        MAE,
        |m, s, c| find(exp, s, exp.settings.main_fleet, sizes[c])?.fleet_mae(m),
    )
}

/// Comparison 4, error rate: the fleet's mean overall error rate per size.
pub fn scarcity_error(exp: &Experiment) -> MethodTable {
    let sizes = exp.settings.scarcity_frames.clone();
    MethodTable::build(
        sizes.iter().map(|f| format!("{f} frames")).collect(),
        &Method::ALL,
        &seeds(exp),
        PERCENT,
        |m, s, c| {
            let round = find(exp, s, exp.settings.main_fleet, sizes[c])?;
            mean(
                round
                    .robots
                    .iter()
                    .map(|r| r.offline.get(&m).map(|o| f64::from(o.overall.error_rate))),
            )
        },
    )
}

/// Comparison 5: the fleet's mean MAE per fleet size.
pub fn fleet(exp: &Experiment) -> MethodTable {
    let fleets = exp.settings.fleets.clone();
    MethodTable::build(
        fleets.iter().map(|f| format!("{f} robots")).collect(),
        &Method::ALL,
        &seeds(exp),
        MAE,
        |m, s, c| find(exp, s, fleets[c], exp.settings.main_frames)?.fleet_mae(m),
    )
}

/// Mean of values that are all present (`None` if any is missing).
fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = values.collect::<Option<_>>()?;
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

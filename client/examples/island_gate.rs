//! The gate that proves there is something to transfer (issue "Policies that
//! drive"): can a learnt PilotNet drive the world in closed loop, and does
//! each robot's own recording leave a gap on its rare situation that its
//! peers' data fills?
//!
//! For every seed, the demo's three robots (suburb, downtown, mountain) record
//! their own data exactly as `parl demo` does (same seeds, the same DART
//! noise, the same balanced validation and held-out sets); then
//!
//! * **local IL**: a PilotNet per robot on its own frames;
//! * **centralised IL**: one PilotNet on all three robots' frames pooled (the
//!   privacy-violating upper reference);
//! * **expert**: the driver that labelled the data.
//!
//! Each is scored on each robot's held-out set (error rate: share of frames
//! with |torque error| > 0.1) and in closed loop in the robot's environment
//! (failure rate: lane departures, collisions, timeouts), per task type.
//! Prints one table per seed and, over seeds, the rare-situation gap.
//!
//! ```sh
//! cargo run --release -p parl-client --example island_gate -- --seeds 0,1,2
//! ```

use std::collections::BTreeMap;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use parl_client::pipeline::dagger::{DaggerConfig, Learner, record_with_recovery};
use parl_client::pipeline::evaluation::{self, ClosedLoopScores, OfflineReport};
use parl_client::pipeline::training::{
    DEFAULT_COLOUR_JITTER, DEFAULT_VALIDATION_DRIVES, TrainedPolicy, TrainingConfig,
    ValidationDrives,
};
use parl_dat::policy::PolicyConfig;
use parl_dat::train::policy::ColourJitter;
use parl_sim::closed_loop::ClosedLoopConfig;
use parl_sim::dataset::Sample;
use parl_sim::environments::{self, Environment};
use parl_sim::frames::{
    DEFAULT_LATE_VIEWS, DEFAULT_SIDE_VIEWS, DEFAULT_STEER_NOISE, RecordingConfig, balanced_eval_set,
};
use parl_sim::world::Task;

/// The demo's robots and how it draws their seeds and balanced sets.
const ROBOTS: [&str; 3] = ["suburb", "downtown", "mountain"];
const HELDOUT_SALT: u64 = 0x00e7_a15e;
const VALIDATION_SALT: u64 = 0x7a1d_a7e5;
/// Mixed into the seed of the closed-loop scenarios.
const CLOSED_LOOP_SALT: u64 = 0xc1_05ed;

#[derive(Debug, Parser)]
struct Args {
    /// Master seeds (the demo's `--seed`).
    #[arg(long, value_delimiter = ',', default_value = "0,1,2")]
    seeds: Vec<u64>,
    /// Frames each robot records.
    #[arg(long, default_value_t = 1000)]
    frames: usize,
    /// Validation frames per task type.
    #[arg(long, default_value_t = 40)]
    validation_per_task: usize,
    /// Held-out frames per task type.
    #[arg(long, default_value_t = 60)]
    heldout_per_task: usize,
    /// Training epochs (the best on validation is kept).
    #[arg(long, default_value_t = 12)]
    epochs: usize,
    #[arg(long, default_value_t = 16)]
    batch_size: usize,
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    /// Closed-loop episodes per task type and robot.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// DART noise while recording (rad).
    #[arg(long, default_value_t = DEFAULT_STEER_NOISE)]
    steer_noise: f32,
    /// Share of recorded frames rendered from a side view.
    #[arg(long, default_value_t = DEFAULT_SIDE_VIEWS)]
    side_views: f32,
    /// Share of the frames before a stopped car rendered from a late lane
    /// change.
    #[arg(long, default_value_t = DEFAULT_LATE_VIEWS)]
    late_views: f32,
    /// Validation drives per task type and environment that rank epochs
    /// before the offline MAE (0: offline MAE only).
    #[arg(long, default_value_t = DEFAULT_VALIDATION_DRIVES)]
    validation_drives: usize,
    /// Repeat the frames of rare task types in training (`balance_tasks`).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    balance_tasks: bool,
    /// Colour augmentation in training: channel gain in 1 ± GAIN, offset in
    /// ± OFFSET (normalised [−1, 1] units).
    #[arg(long, value_name = "GAIN,OFFSET", default_value_t = DEFAULT_COLOUR_JITTER)]
    colour_jitter: ColourJitter,
    /// Policy preset: `pilotnet` (64×128) or `tiny` (16×32).
    #[arg(long, default_value = "pilotnet")]
    policy: String,
    /// DAgger iterations after the expert's recording (0: none).
    #[arg(long, default_value_t = 0)]
    dagger_iterations: usize,
    /// Share of the frames recorded while the learner drives.
    #[arg(long, default_value_t = DaggerConfig::default().learner_share)]
    dagger_share: f32,
    /// Probability that the expert steers a step instead of the learner (β).
    #[arg(long, default_value_t = DaggerConfig::default().expert_share)]
    dagger_expert_share: f32,
    /// Epochs of each DAgger iteration's learner.
    #[arg(long, default_value_t = DaggerConfig::default().training.epochs)]
    dagger_epochs: usize,
    /// Print local and centralised IL's obstacle episodes (start lane, bend,
    /// outcome) and trace the first failed one per robot (stderr).
    #[arg(long)]
    trace: bool,
    /// Split each policy's held-out obstacle error between the frames on the
    /// expert's path and the late views (`balanced_eval_set` alternates
    /// them, six frames a scenario), with the mean signed torque error.
    #[arg(long)]
    approach_detail: bool,
}

/// A policy's scores on one robot.
#[derive(Debug, Clone)]
struct Scores {
    offline: Option<OfflineReport>,
    closed_loop: ClosedLoopScores,
}

impl Scores {
    fn error_rate(&self, task: Task) -> Option<f32> {
        let o = self.offline.as_ref()?;
        o.per_task.get(task.as_str()).map(|s| s.error_rate)
    }
    fn failure_rate(&self, task: Task) -> f32 {
        self.closed_loop
            .failure_rate
            .get(task.as_str())
            .copied()
            .unwrap_or(f32::NAN)
    }
}

struct Robot {
    env: Environment,
    seed: u64,
    train: Vec<Sample>,
    validation: Vec<Sample>,
    heldout: Vec<Sample>,
}

fn samples(frames: Vec<parl_sim::frames::Frame>) -> Vec<Sample> {
    frames.into_iter().map(Sample::from).collect()
}

fn robots(
    args: &Args,
    master: u64,
    policy: &PolicyConfig,
    scratch: &std::path::Path,
) -> Result<Vec<Robot>> {
    let (h, w) = (policy.height as u32, policy.width as u32);
    ROBOTS
        .iter()
        .enumerate()
        .map(|(i, name)| {
            let env = environments::by_name(name).context("built-in environment")?;
            let seed = master.wrapping_mul(1000).wrapping_add(i as u64 + 1);
            let cfg = RecordingConfig {
                height: h,
                width: w,
                steer_noise: args.steer_noise,
                side_views: args.side_views,
                late_views: args.late_views,
                ..RecordingConfig::default()
            };
            let dagger = DaggerConfig {
                iterations: args.dagger_iterations,
                learner_share: args.dagger_share,
                training: TrainingConfig {
                    epochs: args.dagger_epochs,
                    batch_size: args.batch_size,
                    learning_rate: args.learning_rate,
                    balance_tasks: args.balance_tasks,
                    ..TrainingConfig::default()
                },
                expert_share: args.dagger_expert_share,
            };
            let train = samples(record_with_recovery(
                &env,
                seed,
                args.frames,
                cfg,
                &dagger,
                Learner {
                    policy,
                    scratch: &scratch.join(format!("record-{seed}")),
                },
                &mut |i, n| eprintln!("{name}: DAgger iteration {i}, {n} frames"),
            )?);
            let validation = samples(balanced_eval_set(
                &env,
                seed ^ VALIDATION_SALT,
                args.validation_per_task,
                h,
                w,
            ));
            let heldout = samples(balanced_eval_set(
                &env,
                seed ^ HELDOUT_SALT,
                args.heldout_per_task,
                h,
                w,
            ));
            Ok(Robot {
                env,
                seed,
                train,
                validation,
                heldout,
            })
        })
        .collect()
}

fn task_mix(samples: &[Sample]) -> String {
    let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
    for s in samples {
        if let Some(t) = s.task {
            *counts.entry(t.as_str()).or_default() += 1;
        }
    }
    Task::ALL
        .iter()
        .map(|t| format!("{} {}", t.as_str(), counts.get(t.as_str()).unwrap_or(&0)))
        .collect::<Vec<_>>()
        .join(", ")
}

fn main() -> Result<()> {
    let args = Args::parse();
    let policy = match args.policy.as_str() {
        "pilotnet" => PolicyConfig::two_core(),
        "tiny" => PolicyConfig::tiny(),
        other => anyhow::bail!("unknown policy preset {other:?} (pilotnet or tiny)"),
    };
    let scratch = tempfile::tempdir()?;
    // (robot, policy) → per seed scores.
    let mut all: BTreeMap<(String, &str), Vec<Scores>> = BTreeMap::new();
    for &master in &args.seeds {
        let started = Instant::now();
        let robots = robots(&args, master, &policy, scratch.path())?;
        let training = |seed, envs: &[&str]| TrainingConfig {
            epochs: args.epochs,
            batch_size: args.batch_size,
            learning_rate: args.learning_rate,
            seed,
            progress: false,
            balance_tasks: args.balance_tasks,
            validation_drives: (args.validation_drives > 0).then(|| ValidationDrives {
                environments: envs.iter().map(|e| e.to_string()).collect(),
                seed: master ^ VALIDATION_SALT,
                episodes_per_task: args.validation_drives,
            }),
            colour_jitter: args.colour_jitter,
        };
        let closed_loop_seed = master ^ CLOSED_LOOP_SALT;
        let score = |net: &parl_dat::policy::PilotNet, r: &Robot| -> Result<Scores> {
            Ok(Scores {
                offline: Some(evaluation::offline(net, &policy, &r.heldout, 0.1)?),
                closed_loop: evaluation::closed_loop(
                    net,
                    &policy,
                    &r.env,
                    closed_loop_seed,
                    args.episodes,
                ),
            })
        };
        let mut local = Vec::new();
        let mut local_nets = Vec::new();
        for r in &robots {
            eprintln!(
                "seed {master}: {} records {} ({})",
                r.env.name,
                r.train.len(),
                task_mix(&r.train)
            );
            let dir = scratch.path().join(format!("{master}-{}", r.env.name));
            let trained = TrainedPolicy::train_selecting(
                &r.train,
                &r.validation,
                &policy,
                &training(r.seed, &[r.env.name]),
                &dir,
                &mut |_, _| {},
            )?;
            if args.trace {
                trace(
                    "local IL",
                    trained.net(),
                    &policy,
                    &r.env,
                    closed_loop_seed,
                    args.episodes,
                );
            }
            local.push(score(trained.net(), r)?);
            local_nets.push(trained.net().clone());
        }
        let pooled_validation: Vec<Sample> = robots
            .iter()
            .flat_map(|r| r.validation.iter().cloned())
            .collect();
        let centralised = TrainedPolicy::train_selecting(
            robots.iter().flat_map(|r| r.train.iter()),
            &pooled_validation,
            &policy,
            &training(master.wrapping_mul(1000), &ROBOTS),
            &scratch.path().join(format!("{master}-centralised")),
            &mut |_, _| {},
        )?;
        println!(
            "\n### seed {master} ({:.0} s)\n\n| robot | policy | error % turn | obstacle | straight | closed-loop failure % turn | obstacle | straight |\n|---|---|---:|---:|---:|---:|---:|---:|",
            started.elapsed().as_secs_f64()
        );
        for (i, (r, local)) in robots.iter().zip(local).enumerate() {
            let expert = Scores {
                offline: None,
                closed_loop: evaluation::expert_closed_loop(
                    &policy,
                    &r.env,
                    closed_loop_seed,
                    args.episodes,
                ),
            };
            let central = score(centralised.net(), r)?;
            if args.trace {
                trace(
                    "centralised IL",
                    centralised.net(),
                    &policy,
                    &r.env,
                    closed_loop_seed,
                    args.episodes,
                );
            }
            if args.approach_detail {
                for (name, net) in [
                    ("local IL", &local_nets[i]),
                    ("centralised IL", centralised.net()),
                ] {
                    approach_detail(name, net, &policy, r)?;
                }
            }
            for (name, s) in [
                ("expert", expert),
                ("local IL", local),
                ("centralised IL", central),
            ] {
                let pct =
                    |v: Option<f32>| v.map_or("–".to_owned(), |v| format!("{:.0}", 100.0 * v));
                println!(
                    "| {} | {name} | {} | {} | {} | {} | {} | {} |",
                    r.env.name,
                    pct(s.error_rate(Task::Turn)),
                    pct(s.error_rate(Task::Obstacle)),
                    pct(s.error_rate(Task::Straight)),
                    pct(Some(s.failure_rate(Task::Turn))),
                    pct(Some(s.failure_rate(Task::Obstacle))),
                    pct(Some(s.failure_rate(Task::Straight))),
                );
                all.entry((r.env.name.to_owned(), name))
                    .or_default()
                    .push(s);
            }
        }
    }
    println!(
        "\n### rare situation, mean over seeds {:?} ({} episodes per task and seed)\n\n| robot | rare | local IL error % | centralised IL error % | local IL failure % | centralised IL failure % | gate |\n|---|---|---:|---:|---:|---:|---|",
        args.seeds, args.episodes
    );
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    for name in ROBOTS {
        let env = environments::by_name(name).context("built-in environment")?;
        for &task in env.rare_tasks {
            let get = |policy: &str, f: &dyn Fn(&Scores) -> f32| -> Vec<f32> {
                all.get(&(name.to_owned(), policy))
                    .map(|v| v.iter().map(f).collect())
                    .unwrap_or_default()
            };
            let err = |s: &Scores| s.error_rate(task).unwrap_or(f32::NAN);
            let fail = |s: &Scores| s.failure_rate(task);
            let (le, ce) = (
                mean(&get("local IL", &err)),
                mean(&get("centralised IL", &err)),
            );
            let (lf, cf) = (
                mean(&get("local IL", &fail)),
                mean(&get("centralised IL", &fail)),
            );
            let gap = |l: f32, c: f32| l >= 2.0 * c && l - c >= 0.3;
            println!(
                "| {name} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} |",
                task.as_str(),
                100.0 * le,
                100.0 * ce,
                100.0 * lf,
                100.0 * cf,
                if gap(le, ce) && gap(lf, cf) {
                    "met"
                } else {
                    "not met"
                }
            );
        }
    }
    Ok(())
}

/// `--trace`: how each of `net`'s obstacle episodes ended, with its start
/// lane and bend (stderr), and the first failed one step by step: distance
/// to the car, lateral offset, the expert's path, the policy's and the
/// expert's torque.
fn trace(
    label: &str,
    net: &parl_dat::policy::PilotNet,
    policy: &PolicyConfig,
    env: &Environment,
    seed: u64,
    episodes: usize,
) {
    use parl_sim::closed_loop::{Outcome, Policy};
    let cfg = ClosedLoopConfig {
        episodes_per_task: episodes,
        height: policy.height as u32,
        width: policy.width as u32,
        ..ClosedLoopConfig::default()
    };
    let mut p = evaluation::camera_policy(net, policy);
    let all = parl_sim::closed_loop::episodes(&mut p, env, seed, &cfg);
    let obstacle: Vec<_> = all.iter().filter(|e| e.task == Task::Obstacle).collect();
    let line: Vec<String> = obstacle
        .iter()
        .map(|e| {
            format!(
                "{}{}:{}",
                if e.start_lane == parl_sim::world::Lane::Left {
                    "L"
                } else {
                    "R"
                },
                if e.curvature > 0.0 { "+" } else { "-" },
                match e.outcome {
                    Outcome::Completed => "ok",
                    Outcome::LaneDeparture => "off",
                    Outcome::Collision => "hit",
                    Outcome::Timeout => "slow",
                }
            )
        })
        .collect();
    eprintln!("{} {label} obstacle: {}", env.name, line.join(" "));
    let Some(failed) = obstacle.iter().find(|e| e.outcome != Outcome::Completed) else {
        return;
    };
    let world = parl_sim::world::World::scenario(env, Task::Obstacle, failed.world_seed);
    let mut ego = failed.start;
    let mut renderer = parl_sim::render::Renderer::new(cfg.height, cfg.width);
    let mut buffers = parl_sim::render::FrameBuffers::new(cfg.height, cfg.width);
    let expert = parl_sim::expert::Expert::default();
    let o = world.obstacles[0];
    for step in 0..120 {
        renderer.render(&world, &ego, step, &mut buffers);
        let t = p.torque(&parl_sim::closed_loop::Observation {
            rgb: &buffers.rgb,
            world: &world,
            ego: &ego,
        });
        if step % 3 == 0 {
            eprintln!(
                "  s-obs {:6.1} d {:5.2} target {:5.2} policy {:.3} expert {:.3}",
                ego.s - o.s,
                ego.d,
                world.lateral_target(ego.s),
                t,
                expert.torque(&world, &ego)
            );
        }
        ego = world.step(&ego, parl_sim::expert::steer_from_torque(t), cfg.dt);
        if world.collides(&ego) || world.off_road(&ego) || ego.s > o.s + 10.0 {
            eprintln!(
                "  collides {} off road {} at s-obs {:.1}",
                world.collides(&ego),
                world.off_road(&ego),
                ego.s - o.s
            );
            break;
        }
    }
}

/// `--approach-detail`: `net`'s held-out obstacle error rate (> 0.1) and mean
/// signed error (policy − expert) on the frames on the expert's path and on
/// the late views, which `balanced_eval_set` alternates (stdout).
fn approach_detail(
    label: &str,
    net: &parl_dat::policy::PilotNet,
    policy: &PolicyConfig,
    r: &Robot,
) -> Result<()> {
    let obstacle: Vec<&Sample> = r
        .heldout
        .iter()
        .filter(|s| s.task == Some(Task::Obstacle))
        .collect();
    let predicted = parl_client::pipeline::predict::predict_samples(net, policy, &obstacle)?;
    let mut parts = Vec::new();
    for (kind, late) in [("on path", false), ("late views", true)] {
        let errors: Vec<f32> = obstacle
            .iter()
            .zip(&predicted)
            .enumerate()
            .filter(|(k, _)| (k % 2 == 1) == late)
            .map(|(_, (s, p))| p - s.torque.unwrap_or(0.5))
            .collect();
        let n = errors.len().max(1) as f32;
        parts.push(format!(
            "{kind}: {:.0} % of {} over 0.1, mean signed {:+.3}",
            100.0 * errors.iter().filter(|e| e.abs() > 0.1).count() as f32 / n,
            errors.len(),
            errors.iter().sum::<f32>() / n
        ));
    }
    println!(
        "approach detail | {} | {label} | {}",
        r.env.name,
        parts.join("; ")
    );
    Ok(())
}

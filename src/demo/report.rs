//! The report directory: `report.md` (settings, what ran, the tables),
//! `loss_curves.png`, `mae.png`, `environments.png`, and the stdout summary.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use parl_client::pipeline::data::{VALIDATION_BLOCK, VALIDATION_EVERY};
use parl_client::pipeline::evaluation::{ClosedLoopScores, OfflineReport};
use parl_client::pipeline::training::{EpochSelection, FINE_TUNE_MIXES};
use parl_client::pipeline::{RobotOutcome, Transfer};
use parl_server::domain::LabelWeighting;
use parl_server::round::quality::{StyleJudge, StyleScores};
use parl_sim::world::Task;

use super::DemoRun;
use super::charts;
use super::cloud::AugmentedMap;
use super::grid;
use super::settings::ROBOT_ENVIRONMENTS;

/// PARL's steps (design, "A round"), as the demo's round runs them.
const STAGES: [&str; 9] = [
    "Robots: load data (segmenting frames without maps), hold out a balanced evaluation set of their environment, train local IL, evaluate it offline per task type and in closed loop",
    "Operator: OPEN → GENERATOR_TRAINING once every robot joined; the cloud publishes the seeded initial encoder E_0",
    "Federated generator training: each robot trains E ∘ H_i against its multi-scale discriminators and uploads its E; the cloud averages E (FedAvg by sample count) every sub-round",
    "Robots upload style head, discriminator, semantic + instance map bundle, dataset stats, local policy and metrics — never frames",
    "Cloud: Where/What trained on the pooled maps inserts new instances; every augmented map is painted in every robot's style and scored by that robot's discriminator",
    "Labelling farm: each robot labels the maps painted in its own style with its local policy, first adapted to that painted style on its own maps and torques; labels are aggregated robustly per map (each robot's vote weighed by its experience of the map's task type, weighted median, inliers within the bound, strict majority of the weight)",
    "Cloud trains the assisted policy on the labelled painted images that passed the filter and publishes it",
    "Robots fine-tune the assisted policy on their own frames mixed with the labelled maps painted in their style (rehearsal) and evaluate it (offline per task type, closed loop)",
    "Round CLOSED; every intermediate set is a stored artifact of the round",
];

fn pct(v: f32) -> String {
    format!("{:.1}", 100.0 * v)
}

fn task_cell(offline: &OfflineReport, task: &str) -> (String, String) {
    offline
        .per_task
        .get(task)
        .map_or(("–".into(), "–".into()), |s| {
            (pct(s.error_rate), format!("{:.4}", s.mae))
        })
}

fn closed_cell(cl: Option<&ClosedLoopScores>, task: &str) -> String {
    cl.and_then(|c| c.failure_rate.get(task))
        .map_or("–".into(), |v| pct(*v))
}

/// A policy's scores on one robot's held-out set.
struct PolicyScores<'a> {
    offline: &'a OfflineReport,
    closed_loop: Option<&'a ClosedLoopScores>,
}

impl PolicyScores<'_> {
    /// (error %, MAE, closed-loop failure %) for a task type or "all".
    fn cells(&self, task: &str) -> (String, String, String) {
        if task == "all" {
            let o = &self.offline.overall;
            return (
                pct(o.error_rate),
                format!("{:.4}", o.mae),
                self.closed_loop
                    .map_or("–".into(), |c| pct(c.overall_failure_rate)),
            );
        }
        let (e, m) = task_cell(self.offline, task);
        (e, m, closed_cell(self.closed_loop, task))
    }
}

fn local_scores(o: &RobotOutcome) -> PolicyScores<'_> {
    PolicyScores {
        offline: &o.offline,
        closed_loop: o.closed_loop.as_ref(),
    }
}

fn parl_scores(o: &RobotOutcome) -> Option<PolicyScores<'_>> {
    o.parl.as_ref().map(|p| PolicyScores {
        offline: &p.offline,
        closed_loop: p.closed_loop.as_ref(),
    })
}

/// Table IV: per robot × task type, local IL vs PARL (the fine-tuned
/// assisted policy).
fn results_table(run: &DemoRun) -> String {
    let mut t = String::new();
    t.push_str("| robot | task | local IL error % | PARL error % | local IL MAE | PARL MAE | local IL closed-loop failure % | PARL closed-loop failure % |\n");
    t.push_str("|---|---|---:|---:|---:|---:|---:|---:|\n");
    for (world, outcome) in &run.robots {
        let local = local_scores(outcome);
        let parl = parl_scores(outcome);
        for task in Task::ALL.iter().map(|t| t.as_str()).chain(["all"]) {
            let (le, lm, lc) = local.cells(task);
            let (pe, pm, pc) = parl
                .as_ref()
                .map_or(("–".into(), "–".into(), "–".into()), |p| {
                    p.cells(task)
                });
            let _ = writeln!(
                t,
                "| {} | {task} | {le} | {pe} | {lm} | {pm} | {lc} | {pc} |",
                world.name
            );
        }
    }
    t
}

/// Closed-loop failure % per robot × task type of every policy that drove
/// (the expert with privileged state, the others from the camera), with the
/// episodes behind each row.
fn closed_loop_table(run: &DemoRun) -> String {
    let mut t = String::from(
        "| robot | task | episodes | expert | local IL | assisted (before fine-tuning) | PARL | centralised IL |\n|---|---|---:|---:|---:|---:|---:|---:|\n",
    );
    for (world, o) in &run.robots {
        let reference = run.references.iter().find(|r| r.robot == world.name);
        let central = run
            .centralised
            .scores
            .iter()
            .find(|c| c.robot == world.name);
        let policies = [
            reference.and_then(|r| r.expert_closed_loop.as_ref()),
            o.closed_loop.as_ref(),
            reference.and_then(|r| r.assisted_closed_loop.as_ref()),
            o.parl.as_ref().and_then(|p| p.closed_loop.as_ref()),
            central.and_then(|c| c.closed_loop.as_ref()),
        ];
        // Every policy drives the same scenarios (same seed and episodes).
        let Some(episodes) = policies
            .iter()
            .flatten()
            .map(|c| c.episodes_per_task)
            .next()
        else {
            continue;
        };
        for task in Task::ALL.iter().map(|t| t.as_str()).chain(["all"]) {
            let (n, cells): (usize, Vec<String>) = if task == "all" {
                (
                    episodes * Task::ALL.len(),
                    policies
                        .iter()
                        .map(|c| c.map_or("–".into(), |c| pct(c.overall_failure_rate)))
                        .collect(),
                )
            } else {
                (
                    episodes,
                    policies.iter().map(|c| closed_cell(*c, task)).collect(),
                )
            };
            let _ = writeln!(
                t,
                "| {} | {task} | {n} | {} |",
                world.name,
                cells.join(" | ")
            );
        }
    }
    t
}

/// Table V: overall torque MAE on each robot's held-out set, every policy.
fn overall_table(run: &DemoRun) -> String {
    let mut t = String::from(
        "| robot | local IL | assisted (before fine-tuning) | PARL (fine-tuned) | centralised IL | PARL beats local IL |\n|---|---:|---:|---:|---:|---|\n",
    );
    let mut sums = [0f32; 4];
    for (world, o) in &run.robots {
        let central = run
            .centralised
            .scores
            .iter()
            .find(|c| c.robot == world.name)
            .map(|c| c.offline.overall.mae);
        let assisted = o
            .parl
            .as_ref()
            .map(|p| p.assisted_before_fine_tune.overall.mae);
        let parl = o.parl.as_ref().map(|p| p.offline.overall.mae);
        let local = o.offline.overall.mae;
        for (sum, v) in sums.iter_mut().zip([Some(local), assisted, parl, central]) {
            *sum += v.unwrap_or(f32::NAN);
        }
        let cell = |v: Option<f32>| v.map_or("–".into(), |v| format!("{v:.4}"));
        let _ = writeln!(
            t,
            "| {} | {local:.4} | {} | {} | {} | {} |",
            world.name,
            cell(assisted),
            cell(parl),
            cell(central),
            match parl {
                Some(p) if p < local => "yes",
                Some(_) => "**no**",
                None => "–",
            }
        );
    }
    let n = run.robots.len().max(1) as f32;
    let _ = writeln!(
        t,
        "| mean | {:.4} | {:.4} | {:.4} | {:.4} | |",
        sums[0] / n,
        sums[1] / n,
        sums[2] / n,
        sums[3] / n
    );
    t
}

/// "epoch K of N" for a run that chose its epoch on validation frames, and
/// the weight of epoch K's parameters when a fine-tuning run kept a mix of
/// them with the assisted policy (`training::FINE_TUNE_MIXES`).
fn chosen(selection: Option<&EpochSelection>, epochs: usize) -> String {
    selection.map_or_else(
        || format!("last of {epochs} (no validation split)"),
        |s| {
            if s.chosen_mix < 1.0 {
                format!(
                    "{} of {epochs} mixed {:.1} : {:.1} with the assisted policy",
                    s.chosen_epoch,
                    s.chosen_mix,
                    1.0 - s.chosen_mix
                )
            } else {
                format!("{} of {epochs}", s.chosen_epoch)
            }
        },
    )
}

/// Which epoch each policy kept, chosen on validation frames (never on the
/// held-out set the tables report).
fn selection_sentence(run: &DemoRun) -> String {
    let robots: Vec<String> = run
        .robots
        .iter()
        .map(|(w, o)| {
            let parl = o.parl.as_ref().map_or("–".into(), |p| {
                chosen(p.selection.as_ref(), p.fine_tune_losses.len())
            });
            format!(
                "{} ({} validation frames): local IL epoch {}, PARL fine-tuning epoch {parl}",
                w.name,
                o.validation_frames,
                chosen(o.selection.as_ref(), o.epoch_losses.len()),
            )
        })
        .collect();
    let split = if run.settings.validation_per_task > 0 {
        format!(
            "validation set (a balanced development set of its environment, {} frames per task type, drawn like the held-out set from other scenarios: no shared episode or frame; never trained on)",
            run.settings.validation_per_task
        )
    } else {
        format!(
            "validation split (one block of {VALIDATION_BLOCK} consecutive training frames in {VALIDATION_EVERY}, set aside before the round and never trained on)"
        )
    };
    let ranking = if run.settings.validation_drives > 0 {
        format!(
            "the fewest failed validation drives ({} per task type in forced scenarios of its robot's environment, all robots' for centralised IL, from a seed no result is reported on), ties broken by the lowest task-balanced MAE on its robot's {split}",
            run.settings.validation_drives
        )
    } else {
        format!("the lowest task-balanced MAE on its robot's {split}")
    };
    format!(
        "\nEach policy keeps the epoch with {ranking}; fine-tuning may keep epoch 0, the assisted policy as it came, and scores every epoch also mixed back towards it (weights (1 − a)·assisted + a·epoch, a = {} … {}, WiSE-FT): {}; centralised IL (the robots' validation frames pooled) epoch {}.\n",
        FINE_TUNE_MIXES
            .iter()
            .copied()
            .filter(|&m| m < 1.0)
            .fold(0.0, f32::max),
        FINE_TUNE_MIXES.iter().copied().fold(1.0, f32::min),
        robots.join("; "),
        chosen(
            run.centralised.selection.as_ref(),
            run.centralised.epoch_losses.len()
        ),
    )
}

/// How often the paintings look like the robot whose style they carry.
fn fidelity_section(run: &DemoRun) -> String {
    let Some(fid) = &run.fidelity else {
        return String::new();
    };
    let names: Vec<&str> = fid.robots.iter().map(|r| r.robot.as_str()).collect();
    let mut md = format!(
        "\n## Style fidelity\n\nA style classifier (the round's policy network with one output per robot) trained {} epochs on {} real frames of the robots' environments (final cross-entropy {:.3}; in each environment equally many turn, obstacle and straight frames, from scenarios no robot drives, so that the situation cannot tell the styles apart), in the demo process, never by PARL, classifies each robot's real held-out frames and every image the cloud painted in that robot's style. Issue 19 asks for paintings recognised as their robot's style ≥ 90 % of the time, for every robot.\n\n| style (robot) | real held-out recognised | paintings | recognised as this robot | taken for {} |\n|---|---:|---:|---:|---|\n",
        fid.epochs,
        fid.train_frames,
        fid.final_loss,
        names.join(" / ")
    );
    for r in &fid.robots {
        let _ = writeln!(
            md,
            "| {} | {} % ({}) | {} | {} % | {} |",
            r.robot,
            pct(r.real_recognised),
            r.real_frames,
            r.painted,
            pct(r.painted_recognised),
            r.painted_as
                .iter()
                .map(|&v| format!("{} %", pct(v)))
                .collect::<Vec<_>>()
                .join(" / ")
        );
    }
    md
}

/// The cloud's side in numbers: augmentation, filter, labelling farm.
/// One style's paintings of maps from one side: the style robot's own maps or its peers'.
struct SourceTally {
    painted: usize,
    passed: usize,
    score_sum: f32,
}

impl SourceTally {
    fn mean_score(&self) -> f32 {
        self.score_sum / self.painted.max(1) as f32
    }
}

/// `style`'s paintings of its own robot's maps (`own`) or of its peers' maps: an
/// augmented map's name starts with `r<robot id>/` of the robot it came from.
fn source_tally(maps: &[AugmentedMap], style: &StyleScores, own: bool) -> SourceTally {
    let prefix = format!("r{}/", style.style_robot);
    let mut t = SourceTally {
        painted: 0,
        passed: 0,
        score_sum: 0.0,
    };
    for (m, score) in style.scores.iter().enumerate() {
        let Some(map) = maps.get(m) else { continue };
        if map.name.starts_with(&prefix) != own {
            continue;
        }
        t.painted += 1;
        t.passed += usize::from(style.passed.get(m).copied().unwrap_or(false));
        t.score_sum += score;
    }
    t
}

fn cloud_section(run: &DemoRun) -> String {
    let c = &run.cloud;
    let mut md = String::new();
    let _ = writeln!(
        md,
        "Semantic augmentation: {} maps taken from the robots' bundles, {} new instances inserted by Where/What ({} maps received at least one).\n",
        c.maps.len(),
        c.inserted_instances,
        c.maps_with_insertions
    );
    md.push_str(
        "Style augmentation and quality filter: each robot's paintings are judged by its own \
         filter, the share of their pixels in the colours each class takes in the robot's real \
         frames, kept from the threshold the robot calibrated on its own paintings of its \
         validation maps (their 15 % quantile; docs/quality.md); a robot that uploaded no \
         filter is judged by its discriminator's mean patch score against the round's \
         threshold. Own maps are the robot's own (painted back in its style); the paintings \
         of peers' maps that pass are what it rehearses while fine-tuning.\n\n| style (robot) | judge | threshold | painted | passed | pass rate | own maps passed | peers' maps passed | mean score, own / peers' maps |\n|---|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for style in &c.quality.styles {
        let name = robot_name(run, style.style_robot);
        let passed = style.passed.iter().filter(|&&p| p).count();
        let judge = match style.judge {
            StyleJudge::ClassColours => "class colours",
            StyleJudge::Discriminator => "D_j",
        };
        let [own, peers] = [true, false].map(|own| source_tally(&c.maps, style, own));
        let _ = writeln!(
            md,
            "| {name} | {judge} | {:.3} | {} | {passed} | {} % | {} of {} | {} of {} | {:.3} / {:.3} |",
            style.threshold,
            style.scores.len(),
            pct(style.pass_rate),
            own.passed,
            own.painted,
            peers.passed,
            peers.painted,
            own.mean_score(),
            peers.mean_score(),
        );
    }
    if !c.filter_examples.is_empty() {
        md.push_str(
            "\nWhat the filter removed (`filtered.png`): one row per style; on the left the \
             highest-scoring kept paintings, on the right the lowest-scoring removed ones, \
             each under its map.\n\n![filter examples](filtered.png)\n\n| style (robot) | kept (scores) | removed (scores) |\n|---|---|---|\n",
        );
        for ex in &c.filter_examples {
            let list = |v: &[grid::FilterExample]| {
                v.iter()
                    .map(|e| format!("{:.3}", e.score))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} |",
                robot_name(run, ex.style_robot),
                list(&ex.kept),
                list(&ex.removed)
            );
        }
    }
    let f = &c.farm;
    let _ = writeln!(
        md,
        "\nLabelling farm (bound {:.2}, at least {} votes, {}): {} maps, {} kept a label, mean {:.2} votes per kept map, mean inlier spread {:.3}.\n",
        c.labels.bound,
        c.labels.min_labellers,
        match c.labels.weighting {
            LabelWeighting::Experience =>
                "each vote weighed by 1 + the labeller's frames of the map's task type",
            LabelWeighting::Equal => "equal weights",
        },
        f.maps,
        f.kept,
        f.mean_votes,
        f.mean_inlier_spread
    );
    if !f.dropped.is_empty() {
        md.push_str("| dropped because | maps |\n|---|---:|\n");
        for (why, n) in &f.dropped {
            let _ = writeln!(md, "| {why} | {n} |");
        }
        md.push('\n');
    }
    let q = &c.label_quality;
    let _ = writeln!(
        md,
        "Label quality against the source frames' recorded torques (the demo knows them; the cloud does not): {} kept maps, label MAE {:.4} ({} off by more than 0.1; answering 0.5 everywhere: {:.4}).\n",
        q.maps,
        q.label_mae,
        pct(q.label_error_rate) + " %",
        q.constant_mae
    );
    md.push_str("| labeller | answers | vote MAE vs source torque |\n|---|---:|---:|\n");
    for (robot, n) in &f.answers_per_robot {
        let mae = q
            .vote_mae
            .get(robot)
            .map_or_else(|| "–".to_owned(), |m| format!("{m:.4}"));
        let _ = writeln!(md, "| {} | {n} | {mae} |", robot_name(run, *robot));
    }
    let labellers: Vec<i64> = f.answers_per_robot.keys().copied().collect();
    md.push_str("\nBy the task type of the map's source frame (vote MAE per labeller):\n\n| source task | maps | kept | label MAE | off by > 0.1 |");
    for robot in &labellers {
        let _ = write!(md, " {} |", robot_name(run, *robot));
    }
    md.push_str("\n|---|---:|---:|---:|---:|");
    md.push_str(&"---:|".repeat(labellers.len()));
    md.push('\n');
    for (task, t) in &q.by_task {
        let _ = write!(
            md,
            "| {task} | {} | {} | {:.4} | {} % |",
            t.maps,
            t.kept,
            t.label_mae,
            pct(t.label_error_rate)
        );
        for robot in &labellers {
            let mae = t
                .vote_mae
                .get(robot)
                .map_or_else(|| "–".to_owned(), |m| format!("{m:.4}"));
            let _ = write!(md, " {mae} |");
        }
        md.push('\n');
    }
    md
}

/// Bytes each robot sent and received in the round, by artifact kind,
/// beside what FedAvg of the same policy would move per round: PARL ships
/// generator parts, maps, painted images and one policy; FedAvg the policy's
/// parameters both ways every round.
fn communication_section(run: &DemoRun) -> String {
    let kind = |k: &str| k.trim_start_matches("ARTIFACT_KIND_").to_lowercase();
    let by_kind = |transfers: &[Transfer]| -> String {
        let mut sums: BTreeMap<String, (usize, u64)> = BTreeMap::new();
        for t in transfers {
            let e = sums.entry(kind(&t.kind)).or_default();
            e.0 += 1;
            e.1 += t.size;
        }
        sums.into_iter()
            .map(|(k, (n, b))| format!("{k} {n}× {b}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let total = |transfers: &[Transfer]| -> u64 { transfers.iter().map(|t| t.size).sum() };
    let mut md = String::from(
        "\n## Communication\n\nBytes each robot sent and received in the round, as `parl-client` recorded every upload and download, by artifact kind (count × bytes). The figures are the whole PARL round, its generator sub-rounds included. FedAvg of the same policy moves the policy's parameters up and down in every one of its rounds (each way, the size of the robot's LOCAL_POLICY upload).\n\n| robot | sent (B) | received (B) | FedAvg per round, each way (B) | sent, by kind | received, by kind |\n|---|---:|---:|---:|---|---|\n",
    );
    for (w, o) in &run.robots {
        let fedavg = o
            .uploads
            .iter()
            .find(|u| u.kind == "ARTIFACT_KIND_LOCAL_POLICY")
            .map_or("–".to_owned(), |u| u.size.to_string());
        let _ = writeln!(
            md,
            "| {} | {} | {} | {fedavg} | {} | {} |",
            w.name,
            total(&o.uploads),
            total(&o.downloads),
            by_kind(&o.uploads),
            by_kind(&o.downloads)
        );
    }
    md
}

fn robot_name(run: &DemoRun, client_id: i64) -> String {
    run.robots
        .iter()
        .find(|(_, o)| o.client_id as i64 == client_id)
        .map_or_else(|| format!("robot {client_id}"), |(w, _)| w.name.clone())
}

fn cross_table(run: &DemoRun) -> String {
    let c = &run.cross;
    let mut t = String::from("| local policy ↓ / held-out set → |");
    for e in &c.environments {
        let _ = write!(t, " {e} |");
    }
    t.push_str("\n|---|");
    t.push_str(&"---:|".repeat(c.environments.len()));
    t.push('\n');
    for (name, row) in c.policies.iter().zip(&c.matrix) {
        let _ = write!(t, "| {name} |");
        for s in row {
            let _ = write!(t, " {:.4} ({}%) |", s.mae, pct(s.error_rate));
        }
        t.push('\n');
    }
    t
}

/// The tables printed to stdout at the end of a run.
pub fn summary(run: &DemoRun) -> String {
    format!(
        "\nPARL demo ({} preset, seed {}, commit {}), round {}: {}\n\nOverall torque MAE on each robot's held-out set:\n\n{}\nPer task type (error % = share of frames with |torque error| > 0.1):\n\n{}\nClosed-loop failure % of every policy:\n\n{}\nCross-environment MAE of the local policies (error %):\n\n{}\nLabelling farm: {} of {} augmented maps kept a label. Privacy audit: {} stored artifacts, {} robot map bundles ({} grey PNG members), {} cloud-painted images compared with {} robot frames: no frame stored.\nWall time: {:.1} s\n",
        run.settings.preset,
        run.settings.seed,
        super::results::BUILD_COMMIT,
        run.round_id,
        run.stages.join(" → "),
        overall_table(run),
        results_table(run),
        closed_loop_table(run),
        cross_table(run),
        run.cloud.farm.kept,
        run.cloud.farm.maps,
        run.privacy.artifacts,
        run.privacy.bundles,
        run.privacy.members,
        run.privacy.generated_images,
        run.privacy.frames_compared,
        run.wall_seconds(),
    )
}

fn markdown(run: &DemoRun) -> String {
    let s = &run.settings;
    let mut md = String::new();
    let _ = writeln!(md, "# PARL demo report\n");
    let _ = writeln!(
        md,
        "Command: `{}`\n\nCommit: `{}`\n\nEvery number of the result tables below is also in `{}` (the shape: `docs/results-json.md`).\n",
        run.command,
        super::results::BUILD_COMMIT,
        super::results::FILE
    );
    let _ = writeln!(md, "## Settings\n\n| setting | value |\n|---|---|");
    let rows = [
        ("preset", s.preset.to_string()),
        ("master seed", s.seed.to_string()),
        ("robots / environments", ROBOT_ENVIRONMENTS.join(", ")),
        (
            "robot world seeds",
            run.robots
                .iter()
                .map(|(w, _)| w.seed.to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ),
        ("frame size", format!("{}×{}", s.height, s.width)),
        (
            "training frames per robot (own driving)",
            s.train_frames.to_string(),
        ),
        (
            "recording (DART noise rad / side views / late views / DAgger iterations)",
            format!(
                "{} / {} / {} / {}",
                s.steer_noise, s.side_views, s.late_views, s.dagger.iterations
            ),
        ),
        (
            "task-balanced training / validation drives per task type / colour jitter (gain, offset)",
            format!(
                "{} / {} / ±{}, ±{}",
                if s.balance_tasks { "yes" } else { "no" },
                s.validation_drives,
                s.colour_jitter.gain,
                s.colour_jitter.offset
            ),
        ),
        (
            "held-out frames per robot (balanced)",
            format!(
                "{} ({} per task type)",
                3 * s.heldout_per_task,
                s.heldout_per_task
            ),
        ),
        (
            "validation frames per robot (balanced, chooses epochs)",
            if s.validation_per_task > 0 {
                format!(
                    "{} ({} per task type)",
                    3 * s.validation_per_task,
                    s.validation_per_task
                )
            } else {
                "none: one training block in ten".to_owned()
            },
        ),
        (
            "epochs / batch / learning rate",
            format!("{} / {} / {}", s.epochs, s.batch_size, s.learning_rate),
        ),
        (
            "closed-loop episodes per task type",
            s.closed_loop_episodes.to_string(),
        ),
        (
            "labeller adaptation epochs (painted own maps)",
            s.labeller_epochs.to_string(),
        ),
        ("error threshold", "\\|torque error\\| > 0.1".into()),
    ];
    for (k, v) in rows {
        let _ = writeln!(md, "| {k} | {v} |");
    }
    let _ = writeln!(md, "\n## What ran\n");
    let _ = writeln!(
        md,
        "Round {} went through {} (real `parl-server` on loopback, SQLite `parl.db`, robots through `parl-client` over gRPC).\n",
        run.round_id,
        run.stages.join(" → ")
    );
    for stage in STAGES {
        let _ = writeln!(md, "- {stage}");
    }
    let k = &s.round;
    let _ = writeln!(
        md,
        "\nRound config: model preset `{}`, {} generator sub-rounds × {} local epochs, {} maps per robot augmented with {} instances each, filter threshold {}, aggregation bound {}, assisted policy {} epochs, fine-tuning {} epochs.\n",
        k.model_preset,
        k.generator_sub_rounds,
        k.generator_local_epochs,
        k.augment_maps_per_robot,
        k.instances_per_map,
        k.filter_threshold,
        k.aggregation_bound,
        k.assisted_policy_epochs,
        k.fine_tune_epochs
    );
    let _ = writeln!(
        md,
        "Work items of the round:\n\n| kind | state | items |\n|---|---|---:|"
    );
    let mut counts = std::collections::BTreeMap::new();
    for item in &run.pending_work {
        *counts.entry(item).or_insert(0) += 1;
    }
    for ((kind, state), n) in counts {
        let _ = writeln!(md, "| {kind} | {state} | {n} |");
    }
    md.push('\n');
    let _ = writeln!(
        md,
        "## Robots' data\n\n| robot | training frames | turn | obstacle | straight | held-out frames | bundle frames | uploads |\n|---|---:|---:|---:|---:|---:|---:|---|"
    );
    for (w, o) in &run.robots {
        let count = |t: &str| o.train_tasks.get(t).copied().unwrap_or(0);
        let uploads = o
            .uploads
            .iter()
            .map(|u| {
                format!(
                    "{} ({} B)",
                    u.kind.trim_start_matches("ARTIFACT_KIND_").to_lowercase(),
                    u.size
                )
            })
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {uploads} |",
            w.name,
            o.train_frames,
            count("turn"),
            count("obstacle"),
            count("straight"),
            o.heldout_frames,
            o.bundle_frames
        );
    }
    md.push_str(&communication_section(run));
    let _ = writeln!(
        md,
        "\n## Results on each robot's held-out set\n\nLocal IL: the robot's own PilotNet. PARL: the assisted policy the cloud trained on the labelled augmented set, fine-tuned by the robot on its own frames. Centralised IL: one PilotNet trained on all {} raw frames pooled (the privacy-violating upper reference, computed in the demo process, not by PARL). Error % = share of held-out frames with |torque error| > 0.1; closed-loop failure % = lane departures, collisions and timeouts in forced scenarios of the robot's environment.\n\n### Overall torque MAE (the paper's Table V)\n",
        run.centralised.train_frames
    );
    md.push_str(&overall_table(run));
    let rehearsed: Vec<String> = run
        .robots
        .iter()
        .filter_map(|(w, o)| Some(format!("{} {}", w.name, o.parl.as_ref()?.rehearsal_frames)))
        .collect();
    let _ = writeln!(
        md,
        "\nFine-tuning rehearsed the labelled maps painted in the robot's own style beside its own frames: {}.",
        rehearsed.join(", ")
    );
    md.push_str(&selection_sentence(run));
    md.push_str("\n### Per task type (the paper's Table IV)\n\n");
    md.push_str(&results_table(run));
    let closed = closed_loop_table(run);
    if closed.lines().count() > 2 {
        md.push_str("\n### Closed-loop failure %, every policy\n\nEvery policy drives the same forced scenarios of the robot's environment (same seed, episodes and resolution). The expert is the demonstrator whose torques label every frame, driving with privileged state (the world, not the camera): where it fails, the scenario is hard, not the policy. Offline it scores 0 by construction (its labels against themselves; `results.json` has the row).\n\n");
        md.push_str(&closed);
    }
    let _ = writeln!(
        md,
        "\n## The cloud's work\n\n{}\n## Augmentation grid (the paper's Fig. 5)\n\nOne row per source robot: its camera frame (never uploaded; shown from the robot's disk) → its semantic map → the map with instances inserted by Where/What → the augmented map painted in each robot's style ({}).\n\n![augmentation grid](augmentation.png)\n",
        cloud_section(run),
        run.robots
            .iter()
            .map(|(w, _)| w.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    md.push_str(&fidelity_section(run));
    let _ = writeln!(
        md,
        "\n![MAE](mae.png)\n\n## Cross-environment matrix\n\nEach robot's local policy on every environment's held-out set: MAE (error %). The diagonal is the robot's own environment.\n"
    );
    md.push_str(&cross_table(run));
    let _ = writeln!(
        md,
        "\n## Training\n\n![loss curves](loss_curves.png)\n\n## Environments\n\nFrame | semantic | instance for each task type, per environment ({}):\n\n![environments](environments.png)\n",
        ROBOT_ENVIRONMENTS.join(", ")
    );
    let _ = writeln!(
        md,
        "## Privacy audit\n\nAfter the round, every artifact stored for round {} was listed and read back through the Admin service: {} artifacts, {} of them uploaded by robots, all of frame-free kinds (network weights, map bundles, statistics, metrics); {} robot map bundles with {} PNG members, all grey `semantic` / `instance` layers. The {} images the cloud painted were compared pixel for pixel with all {} robot frames (training and held-out): none is a copy.\n",
        run.round_id,
        run.privacy.artifacts,
        run.privacy.robot_artifacts,
        run.privacy.bundles,
        run.privacy.members,
        run.privacy.generated_images,
        run.privacy.frames_compared
    );
    let _ = writeln!(md, "## Wall time\n\n| phase | seconds |\n|---|---:|");
    for (k, v) in &run.seconds {
        let _ = writeln!(md, "| {k} | {v:.1} |");
    }
    for (w, o) in &run.robots {
        let parts = o
            .seconds
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(md, "\n{}: {parts} s", w.name);
    }
    md
}

/// Writes `report.md` and the PNGs into `out`.
pub fn write(out: &Path, run: &DemoRun) -> Result<()> {
    let mut runs: Vec<(String, Vec<f32>)> = run
        .robots
        .iter()
        .map(|(w, o)| {
            (
                format!("local IL {}", w.environment),
                o.epoch_losses.clone(),
            )
        })
        .collect();
    runs.push((
        "centralised IL".into(),
        run.centralised.epoch_losses.clone(),
    ));
    for (w, o) in &run.robots {
        if let Some(p) = &o.parl {
            runs.push((
                format!("PARL fine-tuning {}", w.environment),
                p.fine_tune_losses.clone(),
            ));
        }
    }
    charts::loss_curves(&out.join("loss_curves.png"), &runs)?;
    let groups: Vec<String> = run.robots.iter().map(|(w, _)| w.name.clone()).collect();
    let mut series = Vec::new();
    for task in Task::ALL {
        series.push((
            format!("local IL, {}", task.as_str()),
            run.robots
                .iter()
                .map(|(_, o)| o.offline.per_task.get(task.as_str()).map_or(0.0, |s| s.mae))
                .collect(),
        ));
    }
    series.push((
        "local IL, all".into(),
        run.robots
            .iter()
            .map(|(_, o)| o.offline.overall.mae)
            .collect(),
    ));
    series.push((
        "PARL, all".into(),
        run.robots
            .iter()
            .map(|(_, o)| o.parl.as_ref().map_or(0.0, |p| p.offline.overall.mae))
            .collect(),
    ));
    series.push((
        "centralised IL, all".into(),
        run.robots
            .iter()
            .map(|(w, _)| {
                run.centralised
                    .scores
                    .iter()
                    .find(|c| c.robot == w.name)
                    .map_or(0.0, |c| c.offline.overall.mae)
            })
            .collect(),
    ));
    charts::grouped_bars(
        &out.join("mae.png"),
        "Held-out torque MAE per robot",
        "MAE",
        &groups,
        &series,
    )?;
    let envs: Vec<_> = ROBOT_ENVIRONMENTS
        .iter()
        .filter_map(|n| parl_sim::environments::by_name(n))
        .collect();
    let grid = parl_sim::preview::preview_grid(&envs, run.settings.seed, 64, 128);
    grid.save(out.join("environments.png"))
        .context("writing environments.png")?;
    if !run.cloud.grid.is_empty() {
        grid::augmentation_grid(&run.cloud.grid)?
            .save(out.join("augmentation.png"))
            .context("writing augmentation.png")?;
    }
    if !run.cloud.filter_examples.is_empty() {
        grid::filter_grid(&run.cloud.filter_examples)?
            .save(out.join("filtered.png"))
            .context("writing filtered.png")?;
    }
    let path = out.join("report.md");
    std::fs::write(&path, markdown(run)).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_server::round::quality::ImageSetRef;

    #[test]
    fn a_styles_paintings_are_tallied_by_whose_map_they_paint() {
        let maps: Vec<AugmentedMap> = ["r1/a", "r2/b", "r1/c", "r12/d"]
            .into_iter()
            .map(|name| AugmentedMap {
                name: name.into(),
                semantic: Vec::new(),
                instance: Vec::new(),
            })
            .collect();
        let style = StyleScores {
            style_robot: 1,
            head: "h".into(),
            discriminator: "d".into(),
            image_sets: vec![ImageSetRef {
                sha256: "s".into(),
                first_map: 0,
                frames: 4,
            }],
            judge: StyleJudge::ClassColours,
            threshold: 0.3,
            scores: vec![0.5, 0.2, 0.3, 0.4],
            passed: vec![true, false, true, true],
            pass_rate: 0.75,
        };
        let own = source_tally(&maps, &style, true);
        assert_eq!((own.painted, own.passed), (2, 2));
        assert!((own.mean_score() - 0.4).abs() < 1e-6);
        // r12/ is robot 12's map, not robot 1's.
        let peers = source_tally(&maps, &style, false);
        assert_eq!((peers.painted, peers.passed), (2, 1));
        assert!((peers.mean_score() - 0.3).abs() < 1e-6);
    }
}

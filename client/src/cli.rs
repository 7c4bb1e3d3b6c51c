//! `parl-client` command line: register a robot, show its status, move
//! artifacts, and the operator's debugging calls.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use parl_proto::paging::all_pages;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};

use crate::connection::{Connection, Tls};
use crate::robot_state::RobotState;
use crate::transfer::{download_to_file_with_progress, upload_file_with_progress};

/// How `parl-client` writes its logs (`--log-format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

/// PARL robot client.
#[derive(Debug, Parser)]
#[command(name = "parl-client", version, about)]
pub struct Cli {
    /// The robot's state file (client id + token, mode 0600).
    #[arg(
        long,
        global = true,
        env = "PARL_STATE",
        default_value = "parl-robot.json"
    )]
    pub state: PathBuf,
    /// PEM CA certificate to verify an `https://` server with (default: the
    /// public web PKI roots). Refused with an `http://` server.
    #[arg(long, global = true, env = "PARL_CA")]
    pub ca: Option<PathBuf>,
    /// How logs are written on stderr: `text`, or `json` (one JSON object a
    /// line, for log collectors).
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Enrol this robot and write the state file.
    Register {
        /// Server URL.
        #[arg(long, env = "PARL_SERVER", default_value = "http://127.0.0.1:50051")]
        server: String,
        /// Fleet enrollment key.
        #[arg(long, env = "PARL_ENROLLMENT_KEY", hide_env_values = true)]
        enrollment_key: String,
        /// Robot name.
        #[arg(long)]
        name: String,
    },
    /// Show who this robot is and the rounds it joined.
    Status,
    /// Join an OPEN round.
    Join {
        /// Round id.
        round: u64,
    },
    /// Upload a file as an artifact (resumes an interrupted upload).
    Upload(UploadArgs),
    /// Download an artifact by SHA-256 (resumes a partial download).
    Download {
        /// Lowercase hex SHA-256.
        sha256: String,
        /// Where to write it.
        #[arg(long)]
        out: PathBuf,
    },
    /// List this robot's uploads.
    List {
        /// Only this round.
        #[arg(long, default_value_t = 0)]
        round: u64,
    },
    /// Lease one work item now and print it.
    Poll {
        /// Only this round (0 = any joined round).
        #[arg(long, default_value_t = 0)]
        round: u64,
    },
    /// Complete a leased work item.
    Complete {
        /// Work item id.
        work: u64,
        /// Output artifacts (SHA-256 of your uploads).
        #[arg(long = "output")]
        outputs: Vec<String>,
        /// Result as a JSON object.
        #[arg(long, default_value = "{}")]
        result: String,
    },
    /// Give a leased work item back.
    Fail {
        /// Work item id.
        work: u64,
        /// Why.
        #[arg(long)]
        reason: String,
        /// Do not offer it again.
        #[arg(long)]
        permanent: bool,
    },
    /// Operator calls (need the admin token).
    Admin(AdminArgs),
    /// The built-in driving world: list environments, generate datasets, preview.
    Sim(crate::sim_cmd::SimArgs),
    /// Run this robot's part of a round until it closes: local IL on
    /// `--data`, then the work the server leases (generator sub-rounds,
    /// uploads, labelling, fine-tuning).
    Run(crate::run_cmd::RunArgs),
}

/// What to upload: the robot's and the operator's upload take the same.
#[derive(Debug, Args)]
pub struct UploadArgs {
    /// The file.
    pub file: PathBuf,
    /// Artifact kind, e.g. `style_head`, `map_bundle`, `metrics`.
    #[arg(long, value_parser = parse_kind)]
    pub kind: ArtifactKind,
    /// Round it belongs to (0 for none).
    #[arg(long, default_value_t = 0)]
    pub round: u64,
}

/// Operator options.
#[derive(Debug, Args)]
pub struct AdminArgs {
    /// Server URL.
    #[arg(long, env = "PARL_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Admin token.
    #[arg(long, env = "PARL_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: String,
    /// Operator call.
    #[command(subcommand)]
    pub command: AdminCommand,
}

/// Operator calls.
#[derive(Debug, Subcommand)]
pub enum AdminCommand {
    /// Start a round with default config (or a few overrides).
    StartRound {
        /// Lease length, seconds.
        #[arg(long, default_value_t = 0)]
        lease_seconds: u32,
        /// Robots needed to leave OPEN.
        #[arg(long, default_value_t = 0)]
        min_robots: u32,
        /// Steering policy every robot and the cloud train: `pilotnet`
        /// (Bojarski et al. 2016) or `tiny` (tests); empty: the model preset's own.
        #[arg(long, default_value = "pilotnet")]
        policy_preset: String,
    },
    /// Show a round with its history.
    Round {
        /// Round id.
        round: u64,
    },
    /// List rounds.
    Rounds,
    /// Move a round to a stage, e.g. `generator_training` or `failed`.
    Advance {
        /// Round id.
        round: u64,
        /// Stage to enter.
        #[arg(value_parser = parse_stage)]
        to: RoundStage,
        /// Why.
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// List registered robots.
    Robots,
    /// List a round's work items.
    Work {
        /// Round id.
        round: u64,
    },
    /// Upload a cloud-owned artifact (e.g. the initial shared encoder).
    Upload(UploadArgs),
    /// Revoke a robot's token at once (its open streams end, its leases go back).
    Revoke {
        /// The robot's client id.
        client_id: u64,
        /// Why (kept with the robot).
        #[arg(long, default_value = "")]
        reason: String,
    },
    /// Create an enrollment key admitting `--uses` registrations; prints the key once.
    CreateEnrollmentKey {
        /// Registrations it admits (1 = single-use).
        #[arg(long, default_value_t = 1)]
        uses: u32,
        /// Lifetime in seconds (0 = no expiry).
        #[arg(long, default_value_t = 0)]
        ttl_seconds: u64,
        /// Free-text label.
        #[arg(long, default_value = "")]
        label: String,
    },
    /// List created enrollment keys and their uses.
    EnrollmentKeys,
    /// Revoke an enrollment key: it admits no more robots.
    RevokeEnrollmentKey {
        /// The key's id.
        id: u64,
    },
}

fn parse_kind(s: &str) -> Result<ArtifactKind, String> {
    let name = format!("ARTIFACT_KIND_{}", s.to_ascii_uppercase().replace('-', "_"));
    ArtifactKind::from_str_name(&name)
        .filter(|k| *k != ArtifactKind::Unspecified)
        .ok_or_else(|| format!("unknown artifact kind {s}"))
}

fn parse_stage(s: &str) -> Result<RoundStage, String> {
    let name = format!("ROUND_STAGE_{}", s.to_ascii_uppercase().replace('-', "_"));
    RoundStage::from_str_name(&name)
        .filter(|k| *k != RoundStage::Unspecified)
        .ok_or_else(|| format!("unknown round stage {s}"))
}

/// Runs a parsed command line.
pub async fn run(cli: Cli) -> Result<()> {
    let tls = cli.ca.as_deref().map(Tls::from_ca_file).transpose()?;
    match cli.command {
        Command::Register {
            server,
            enrollment_key,
            name,
        } => register(&cli.state, &server, tls.as_ref(), &enrollment_key, &name).await,
        Command::Admin(args) => admin(args, tls.as_ref()).await,
        // Rendering is CPU-bound: keep it off the async runtime's threads.
        Command::Sim(args) => {
            tokio::task::spawn_blocking(move || crate::sim_cmd::run(args)).await?
        }
        Command::Run(mut args) => {
            args.tls = tls;
            crate::run_cmd::run(&cli.state, args).await
        }
        command => robot_command(&cli.state, tls.as_ref(), command).await,
    }
}

async fn register(
    state: &std::path::Path,
    server: &str,
    tls: Option<&Tls>,
    enrollment_key: &str,
    name: &str,
) -> Result<()> {
    let conn = Connection::connect_with(server, None, tls).await?;
    let response = conn
        .register(enrollment_key, name)
        .await
        .context("register")?;
    let robot = RobotState {
        server: server.to_owned(),
        client_id: response.client_id,
        token: response.token,
        name: name.to_owned(),
    };
    robot.save(state)?;
    println!(
        "registered robot {} ({name}); state in {}",
        robot.client_id,
        state.display()
    );
    Ok(())
}

async fn robot_command(state: &std::path::Path, tls: Option<&Tls>, command: Command) -> Result<()> {
    let robot = RobotState::load(state)
        .with_context(|| "no robot state: run `parl-client register` first")?;
    let conn = Connection::connect_with(&robot.server, Some(&robot.token), tls).await?;
    let mut client = conn.robot();
    match command {
        Command::Status => {
            let me = client.who_am_i(pb::WhoAmIRequest {}).await?.into_inner();
            println!("robot {} ({}) at {}", me.client_id, me.name, robot.server);
            for round_id in me.rounds {
                let round = client
                    .get_round(pb::GetRoundRequest { round_id })
                    .await?
                    .into_inner();
                println!("  round {round_id}: {}", stage_name(round.stage));
            }
        }
        Command::Join { round } => {
            let joined = client
                .join_round(pb::JoinRoundRequest { round_id: round })
                .await?
                .into_inner();
            println!("joined round {round}");
            if let Some(encoder) = joined.shared_encoder {
                println!("  shared encoder {}", encoder.sha256);
            }
        }
        Command::Upload(UploadArgs { file, kind, round }) => {
            let bar = byte_progress(&format!("upload {}", file.display()));
            let response = upload_file_with_progress(&conn, &file, kind, round, &bar).await?;
            bar.finish_and_clear();
            let info = response.artifact.context("server sent no artifact info")?;
            println!(
                "{} {} bytes{}",
                info.sha256,
                info.size,
                if response.deduplicated {
                    " (already stored)"
                } else {
                    ""
                }
            );
        }
        Command::Download { sha256, out } => {
            let bar = byte_progress(&format!("download {}", out.display()));
            let info = download_to_file_with_progress(&conn, &sha256, &out, &bar).await?;
            bar.finish_and_clear();
            println!("{} {} bytes -> {}", info.sha256, info.size, out.display());
        }
        Command::List { round } => {
            let request = pb::ListArtifactsRequest {
                round_id: round,
                ..Default::default()
            };
            let artifacts = all_pages(request, |r| {
                let mut client = client.clone();
                async move { client.list_artifacts(r).await }
            })
            .await?;
            for a in artifacts {
                println!(
                    "{} {:>12} {} round {}",
                    a.sha256,
                    a.size,
                    kind_name(a.kind),
                    a.round_id
                );
            }
        }
        Command::Poll { round } => {
            let polled = client
                .poll_work(pb::PollWorkRequest { round_id: round })
                .await?
                .into_inner();
            match polled.item {
                Some(item) => println!("{item:#?}"),
                None => println!("no work now"),
            }
        }
        Command::Complete {
            work,
            outputs,
            result,
        } => {
            let done = client
                .complete_work(pb::CompleteWorkRequest {
                    work_id: work,
                    outputs,
                    result_json: result,
                })
                .await?;
            println!("{:#?}", done.into_inner().item);
        }
        Command::Fail {
            work,
            reason,
            permanent,
        } => {
            let failed = client
                .fail_work(pb::FailWorkRequest {
                    work_id: work,
                    reason,
                    permanent,
                })
                .await?;
            println!("{:#?}", failed.into_inner().item);
        }
        Command::Register { .. } | Command::Admin(_) | Command::Sim(_) | Command::Run(_) => {
            bail!("handled elsewhere")
        }
    }
    Ok(())
}

async fn admin(args: AdminArgs, tls: Option<&Tls>) -> Result<()> {
    let conn = Connection::connect_with(&args.server, Some(&args.admin_token), tls).await?;
    let mut admin = conn.operator();
    match args.command {
        AdminCommand::StartRound {
            lease_seconds,
            min_robots,
            policy_preset,
        } => {
            let config = pb::RoundConfig {
                lease_seconds,
                min_robots,
                policy_preset,
                ..Default::default()
            };
            let round = admin
                .start_round(pb::StartRoundRequest {
                    config: Some(config),
                })
                .await?
                .into_inner();
            println!("round {} started", round.id);
        }
        AdminCommand::Round { round } => {
            println!(
                "{:#?}",
                admin
                    .get_round(pb::GetRoundRequest { round_id: round })
                    .await?
                    .into_inner()
            );
        }
        AdminCommand::Rounds => {
            for round in conn.operator_rounds().await? {
                println!(
                    "round {}: {} ({} robots)",
                    round.id,
                    stage_name(round.stage),
                    round.participants.len()
                );
            }
        }
        AdminCommand::Advance { round, to, reason } => {
            let round = admin
                .advance_round(pb::AdvanceRoundRequest {
                    round_id: round,
                    to: to as i32,
                    reason,
                })
                .await?
                .into_inner();
            println!("round {} is now {}", round.id, stage_name(round.stage));
        }
        AdminCommand::Robots => {
            for robot in conn.operator_robots().await? {
                let revoked = if robot.revoked_at != 0 {
                    format!(" (revoked at {})", robot.revoked_at)
                } else {
                    String::new()
                };
                println!("{} {}{revoked}", robot.client_id, robot.name);
            }
        }
        AdminCommand::Work { round } => {
            for item in conn.operator_work_items(round).await? {
                println!("{:#?}", item);
            }
        }
        AdminCommand::Upload(UploadArgs { file, kind, round }) => {
            let info = crate::transfer::admin_upload_file(&conn, &file, kind, round).await?;
            println!("{} {} bytes", info.sha256, info.size);
        }
        AdminCommand::Revoke { client_id, reason } => {
            let revoked = admin
                .revoke_robot(pb::RevokeRobotRequest { client_id, reason })
                .await?
                .into_inner();
            println!(
                "robot {client_id} revoked: {} work items offered again, {} open streams ended",
                revoked.released_leases, revoked.ended_streams
            );
        }
        AdminCommand::CreateEnrollmentKey {
            uses,
            ttl_seconds,
            label,
        } => {
            let created = admin
                .create_enrollment_key(pb::CreateEnrollmentKeyRequest {
                    max_uses: uses,
                    ttl_seconds,
                    label,
                })
                .await?
                .into_inner();
            let info = created.info.context("server sent no key info")?;
            // The key on stdout alone, so scripts can capture it; the rest on stderr.
            eprintln!(
                "enrollment key {} admits {} registration(s){}",
                info.id,
                info.max_uses,
                if info.expires_at != 0 {
                    format!(" until {}", info.expires_at)
                } else {
                    String::new()
                }
            );
            println!("{}", created.key);
        }
        AdminCommand::EnrollmentKeys => {
            let keys = all_pages(pb::ListEnrollmentKeysRequest::default(), |r| {
                let mut admin = admin.clone();
                async move { admin.list_enrollment_keys(r).await }
            })
            .await?;
            for key in keys {
                let state = if key.revoked_at != 0 {
                    "revoked"
                } else if key.uses >= key.max_uses {
                    "used up"
                } else {
                    "live"
                };
                println!(
                    "{} {}/{} uses {state} expires {} {}",
                    key.id,
                    key.uses,
                    key.max_uses,
                    if key.expires_at == 0 {
                        "never".to_owned()
                    } else {
                        key.expires_at.to_string()
                    },
                    key.label
                );
            }
        }
        AdminCommand::RevokeEnrollmentKey { id } => {
            let key = admin
                .revoke_enrollment_key(pb::RevokeEnrollmentKeyRequest { id })
                .await?
                .into_inner();
            println!(
                "enrollment key {} revoked after {} of {} uses",
                key.id, key.uses, key.max_uses
            );
        }
    }
    Ok(())
}

fn stage_name(stage: i32) -> &'static str {
    RoundStage::try_from(stage).map_or("UNKNOWN", |s| s.as_str_name())
}

fn kind_name(kind: i32) -> &'static str {
    ArtifactKind::try_from(kind).map_or("UNKNOWN", |k| k.as_str_name())
}

/// A bar in bytes on stderr; indicatif draws nothing when stderr is not a
/// terminal, so scripts and logs get only the result line.
fn byte_progress(what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} {wide_bar} {bytes}/{total_bytes} {binary_bytes_per_sec} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_message(what.to_owned());
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_format_is_a_global_flag_with_text_by_default() {
        let parse = |args: &[&str]| Cli::try_parse_from(args.iter().copied());
        assert_eq!(
            parse(&["parl-client", "status"]).expect("ok").log_format,
            LogFormat::Text
        );
        let json = parse(&["parl-client", "status", "--log-format", "json"]).expect("ok");
        assert_eq!(json.log_format, LogFormat::Json);
        assert!(parse(&["parl-client", "--log-format", "xml", "status"]).is_err());
    }

    #[test]
    fn run_reads_several_data_directories_each_in_its_format() {
        use crate::pipeline::data::DataFormat;
        let parse = |args: &[&str]| Cli::try_parse_from(args.iter().copied());
        let cli = parse(&[
            "parl-client",
            "run",
            "--round",
            "1",
            "--data",
            "drives",
            "--format",
            "airsim",
            "--data",
            "annotated",
            "--format",
            "cityscapes",
        ])
        .expect("ok");
        let Command::Run(args) = cli.command else {
            panic!("not run")
        };
        assert_eq!(
            args.data,
            [PathBuf::from("drives"), PathBuf::from("annotated")]
        );
        assert_eq!(args.format, [DataFormat::Airsim, DataFormat::Cityscapes]);
        let Command::Run(args) = parse(&["parl-client", "run", "--round", "1", "--data", "d"])
            .expect("ok")
            .command
        else {
            panic!("not run")
        };
        assert!(args.format.is_empty(), "ours unless told");
        let err = parse(&[
            "parl-client",
            "run",
            "--round",
            "1",
            "--data",
            "d",
            "--format",
            "kitti",
        ])
        .expect_err("unknown format");
        assert!(
            err.to_string()
                .contains("possible values: ours, cityscapes, airsim"),
            "{err}"
        );
        assert!(
            parse(&["parl-client", "run", "--round", "1"]).is_err(),
            "--data is required"
        );
    }
}

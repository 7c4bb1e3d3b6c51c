//! The cloud side of the demo: a real `parl-server` on 127.0.0.1:0 with a
//! fresh SQLite file, whose round coordinator runs the cloud steps, and the
//! operator's round control through the Admin service (start a round, move
//! it out of OPEN, read it and its work items back).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use parl_client::Connection;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use parl_server::Config;

use super::settings::DemoSettings;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// Secrets of the demo's private, loopback-only server.
pub const ENROLLMENT_KEY: &str = "parl-demo-enrollment";
/// The operator token of the demo's server.
pub const ADMIN_TOKEN: &str = "parl-demo-admin";

/// A running in-process server.
#[derive(Debug)]
pub struct DemoServer {
    /// `http://127.0.0.1:PORT`.
    pub url: String,
    /// Its SQLite file.
    pub db: PathBuf,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<Result<(), parl_server::ServeError>>,
}

impl DemoServer {
    /// Starts a server on a free loopback port with a fresh database in
    /// `dir`; LOCAL_POLICY uploads are checked against `policy`'s tensors.
    pub async fn start(dir: &Path, policy: &PolicyConfig) -> Result<Self> {
        let db = dir.join("parl.db");
        for suffix in ["", "-wal", "-shm"] {
            let stale = PathBuf::from(format!("{}{suffix}", db.display()));
            if stale.exists() {
                std::fs::remove_file(&stale)
                    .with_context(|| format!("removing {}", stale.display()))?;
            }
        }
        let mut config = Config {
            db: db.clone(),
            enrollment_key: ENROLLMENT_KEY.into(),
            admin_token: ADMIN_TOKEN.into(),
            read_connections: 4,
            ..Config::default()
        };
        for (name, shape) in PilotNet::tensor_specs(policy)? {
            let shape = shape.iter().map(|&d| d as u64).collect();
            config
                .model_specs
                .insert(ArtifactKind::LocalPolicy, name, shape);
        }
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}", listener.local_addr()?);
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(parl_server::serve_on(listener, config, async {
            let _ = stopped.await;
        }));
        Ok(Self {
            url,
            db,
            stop: Some(stop),
            task,
        })
    }

    /// An operator connection.
    pub async fn operator(&self) -> Result<Connection> {
        Ok(Connection::connect(&self.url, Some(ADMIN_TOKEN)).await?)
    }

    /// Registers a robot with the enrollment key; its connection.
    pub async fn register(&self, name: &str) -> Result<Connection> {
        let anonymous = Connection::connect(&self.url, None).await?;
        let registered = anonymous
            .register(ENROLLMENT_KEY, name)
            .await
            .context("register")?;
        Ok(anonymous.with_token(&registered.token)?)
    }

    /// Stops the server and waits until the database is closed.
    pub async fn stop(mut self) -> Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.context("server task")??;
        Ok(())
    }
}

/// Starts a round that needs all `robots` to join, at the demo's resolution,
/// configured by the demo's size.
pub async fn start_round(
    operator: &Connection,
    robots: u32,
    s: &DemoSettings,
) -> Result<pb::Round> {
    let k = &s.round;
    let config = pb::RoundConfig {
        min_robots: robots,
        image_height: s.height,
        image_width: s.width,
        model_preset: k.model_preset.into(),
        policy_preset: k.policy_preset.into(),
        generator_sub_rounds: k.generator_sub_rounds,
        generator_local_epochs: k.generator_local_epochs,
        augment_maps_per_robot: k.augment_maps_per_robot,
        instances_per_map: k.instances_per_map,
        filter_threshold: k.filter_threshold,
        aggregation_bound: k.aggregation_bound,
        assisted_policy_epochs: k.assisted_policy_epochs,
        fine_tune_epochs: k.fine_tune_epochs,
        label_weighting: parl_server::api::convert::label_weighting_proto(k.label_weighting) as i32,
        ..Default::default()
    };
    Ok(operator
        .operator()
        .start_round(pb::StartRoundRequest {
            config: Some(config),
        })
        .await?
        .into_inner())
}

/// Moves the round to `to` (the server refuses an illegal move).
pub async fn advance(
    operator: &Connection,
    round_id: u64,
    to: RoundStage,
    reason: &str,
) -> Result<pb::Round> {
    let round = operator
        .operator()
        .advance_round(pb::AdvanceRoundRequest {
            round_id,
            to: to as i32,
            reason: reason.into(),
        })
        .await?
        .into_inner();
    if round.stage != to as i32 {
        bail!("round {round_id} did not enter {}", to.as_str_name());
    }
    Ok(round)
}

/// The round as stored.
pub async fn round(operator: &Connection, round_id: u64) -> Result<pb::Round> {
    Ok(operator
        .operator()
        .get_round(pb::GetRoundRequest { round_id })
        .await?
        .into_inner())
}

/// Waits until `robots` robots have joined; `alive()` false (a robot task
/// ended) stops the wait with an error, so a failed robot never hangs it.
pub async fn wait_joined(
    operator: &Connection,
    round_id: u64,
    robots: usize,
    alive: impl Fn() -> bool,
) -> Result<()> {
    loop {
        let ok = alive();
        if round(operator, round_id).await?.participants.len() >= robots {
            return Ok(());
        }
        if !ok {
            bail!("a robot stopped before every robot joined round {round_id}");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The round's work items (to report what is queued).
pub async fn work_items(operator: &Connection, round_id: u64) -> Result<Vec<pb::WorkItem>> {
    Ok(operator.operator_work_items(round_id).await?)
}

//! The cloud side of the demo as far as this slice goes: a real
//! `parl-server` on 127.0.0.1:0 with a fresh SQLite file, and the operator's
//! round control through the Admin service.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use parl_client::Connection;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use parl_server::Config;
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
            .robot()
            .register(pb::RegisterRequest {
                enrollment_key: ENROLLMENT_KEY.into(),
                name: name.to_owned(),
            })
            .await
            .context("register")?
            .into_inner();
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

/// Starts a round that needs all `robots` to join, at the demo's resolution.
pub async fn start_round(
    operator: &Connection,
    robots: u32,
    height: u32,
    width: u32,
) -> Result<pb::Round> {
    let config = pb::RoundConfig {
        min_robots: robots,
        image_height: height,
        image_width: width,
        model_preset: if height == 16 { "tiny" } else { "two_core" }.into(),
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

/// Leaves OPEN for GENERATOR_TRAINING once every robot has joined (the
/// server refuses with fewer than `min_robots`). The TRAIN_GENERATOR items
/// it queues wait for the federated generator training of the next slice.
pub async fn advance_to_generator_training(
    operator: &Connection,
    round_id: u64,
) -> Result<pb::Round> {
    let round = operator
        .operator()
        .advance_round(pb::AdvanceRoundRequest {
            round_id,
            to: RoundStage::GeneratorTraining as i32,
            reason: "all robots joined and uploaded their local results".into(),
        })
        .await?
        .into_inner();
    if round.stage != RoundStage::GeneratorTraining as i32 {
        bail!("round {round_id} did not enter GENERATOR_TRAINING");
    }
    Ok(round)
}

/// The round's work items (to report what is queued).
pub async fn work_items(operator: &Connection, round_id: u64) -> Result<Vec<pb::WorkItem>> {
    Ok(operator
        .operator()
        .list_work_items(pb::ListWorkItemsRequest { round_id })
        .await?
        .into_inner()
        .items)
}

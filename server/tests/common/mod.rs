//! Harness for the coordinator tests: a real server on 127.0.0.1:0 over a
//! SQLite file that can outlive it, and scripted robots that speak the
//! round contract (docs/round.md) over gRPC without training anything:
//! they upload parl-dat-initialised networks of the round's shapes, small
//! map bundles of synthetic streets, and answer LABEL items with a rule.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use image::{ImageBuffer, Luma};
use parl_client::Connection;
use parl_dat::checkpoint::{
    ParameterSet, parameters_of, to_safetensors_bytes, validate_safetensors,
};
use parl_dat::discriminator::MultiscaleDiscriminator;
use parl_dat::generator::{Encoder, StyleHead};
use parl_dat::init::seeded_var_builder;
use parl_dat::policy::PilotNet;
use parl_dat::testing::street_layout::synthetic_street_map;
use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, WorkKind};
use parl_server::Config;
use parl_server::store::sha256_hex;
use parl_test_support::{
    LoopbackServer, ServerKeys, collect_download, map_bundle_of, spawn_serve_with_env,
};
// For the test files that include this module; each uses some.
#[allow(unused_imports)]
pub use parl_test_support::{assert_closed, table_names, upload_messages};
use tokio::task::JoinHandle;
use tonic::Code;

pub const ENROLLMENT_KEY: &str = "coordinator-test-key";
pub const ADMIN_TOKEN: &str = "coordinator-test-admin";
const KEYS: ServerKeys = ServerKeys {
    enrollment_key: ENROLLMENT_KEY,
    admin_token: ADMIN_TOKEN,
};
/// The test rounds' resolution: the synthetic street layout's.
pub const H: u32 = parl_dat::testing::street_layout::H as u32;
pub const W: u32 = parl_dat::testing::street_layout::W as u32;
/// Bounds every wait on the server, so a broken coordinator fails the test
/// instead of hanging it (not a timing assertion: generous on purpose).
pub const HANG_GUARD: Duration = Duration::from_secs(600);

/// A running server: in this process, or the `parl-server` binary as a
/// child process (which a test can SIGKILL).
pub struct TestServer {
    pub url: String,
    serving: Option<LoopbackServer>,
    process: Option<std::process::Child>,
}

impl TestServer {
    /// Serves the database at `db` (created if needed).
    pub async fn start(db: &Path) -> Self {
        Self::start_with(db, |_| {}).await
    }

    /// Serves the database at `db` with a config `tweak` adjusts.
    pub async fn start_with(db: &Path, tweak: impl FnOnce(&mut Config)) -> Self {
        let mut config = KEYS.config(db, 4);
        tweak(&mut config);
        let serving = LoopbackServer::start(config).await;
        Self {
            url: serving.url.clone(),
            serving: Some(serving),
            process: None,
        }
    }

    /// Starts the `parl-server` binary on `listen` (`127.0.0.1:0`, or the
    /// address of a server it replaces) over the database at `db`, with
    /// `extra` flags; reads the address it prints.
    pub fn spawn_binary(db: &Path, listen: &str, extra: &[&str]) -> Self {
        Self::spawn_binary_with_env(db, listen, extra, &[])
    }

    /// [`Self::spawn_binary`] with `env` added to the server's environment.
    pub fn spawn_binary_with_env(
        db: &Path,
        listen: &str,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Self {
        let binary = Path::new(env!("CARGO_BIN_EXE_parl-server"));
        let (child, url) = spawn_serve_with_env(binary, db, listen, KEYS, extra, env);
        Self {
            url,
            serving: None,
            process: Some(child),
        }
    }

    /// `host:port` it listens on.
    pub fn listen_addr(&self) -> String {
        self.url.trim_start_matches("http://").to_owned()
    }

    /// Waits for the child process to end by itself (a crash point) and
    /// reaps it; panics if it exits cleanly.
    pub fn wait_for_crash(mut self) {
        let mut child = self.process.take().expect("a server binary");
        let status = child.wait().expect("reap");
        assert!(
            !status.success(),
            "the server was to die, it exited {status}"
        );
    }

    /// SIGKILLs the child process (no shutdown, no last writes) and reaps it.
    pub fn kill(mut self) {
        let mut child = self.process.take().expect("a server binary to kill");
        child.kill().expect("SIGKILL");
        child.wait().expect("reap");
    }

    pub async fn connect(&self, token: Option<&str>) -> Connection {
        Connection::connect(&self.url, token)
            .await
            .expect("connect")
    }

    pub async fn admin(&self) -> Connection {
        self.connect(Some(ADMIN_TOKEN)).await
    }

    /// Registers a robot: (client id, token).
    pub async fn register(&self, name: &str) -> (u64, String) {
        let response = self
            .connect(None)
            .await
            .register(ENROLLMENT_KEY, name)
            .await
            .expect("register");
        (response.client_id, response.token)
    }

    /// Stops gracefully (the coordinator too) and waits; a child process
    /// gets SIGTERM.
    pub async fn stop(mut self) {
        if let Some(serving) = self.serving.take() {
            serving.stop().await;
        }
        if let Some(mut child) = self.process.take() {
            // SAFETY: kill(2) on our own child's pid, which is not reaped yet.
            unsafe {
                libc::kill(child.id() as i32, libc::SIGTERM);
            }
            let status = child.wait().expect("reap");
            assert!(status.success(), "parl-server exited with {status}");
        }
    }
}

impl Drop for TestServer {
    /// A test that panics still leaves no server process behind.
    fn drop(&mut self) {
        if let Some(mut child) = self.process.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// A fresh database path in a directory that lives as long as the guard.
pub fn database() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("parl.db");
    (dir, path)
}

/// The round config of the tests: tiny preset at the street layout's size,
/// few maps, small label tasks.
pub fn round_config(robots: u32, lease_seconds: u32) -> pb::RoundConfig {
    pb::RoundConfig {
        generator_sub_rounds: 2,
        model_preset: "tiny".into(),
        image_height: H,
        image_width: W,
        min_robots: robots,
        lease_seconds,
        augment_maps_per_robot: 5,
        label_task_frames: 4,
        assisted_policy_epochs: 2,
        ..Default::default()
    }
}

/// Starts a round, lets `tokens` join it and advances it to generator
/// training; returns its id.
pub async fn start_round(server: &TestServer, config: pb::RoundConfig, tokens: &[String]) -> u64 {
    let mut ops = server.admin().await.operator();
    let round = ops
        .start_round(pb::StartRoundRequest {
            config: Some(config),
        })
        .await
        .expect("start round")
        .into_inner();
    for token in tokens {
        server
            .connect(Some(token))
            .await
            .robot()
            .join_round(pb::JoinRoundRequest { round_id: round.id })
            .await
            .expect("join");
    }
    let moved = ops
        .advance_round(pb::AdvanceRoundRequest {
            round_id: round.id,
            to: RoundStage::GeneratorTraining as i32,
            reason: "all robots joined".into(),
        })
        .await
        .expect("advance")
        .into_inner();
    assert_eq!(moved.stage, RoundStage::GeneratorTraining as i32);
    round.id
}

pub async fn get_round(server: &TestServer, round_id: u64) -> pb::Round {
    server
        .admin()
        .await
        .operator()
        .get_round(pb::GetRoundRequest { round_id })
        .await
        .expect("get round")
        .into_inner()
}

/// Waits until the round reaches `stage` or a terminal stage; returns it.
pub async fn wait_for_stage(server: &TestServer, round_id: u64, stage: RoundStage) -> pb::Round {
    tokio::time::timeout(HANG_GUARD, async {
        loop {
            let round = get_round(server, round_id).await;
            let terminal = [RoundStage::Closed as i32, RoundStage::Failed as i32];
            if round.stage >= stage as i32 || terminal.contains(&round.stage) {
                return round;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await
    .expect("the round moves on")
}

/// Every stage of a round that runs to the end, in order.
pub const FULL_ROUND: [RoundStage; 8] = [
    RoundStage::Open,
    RoundStage::GeneratorTraining,
    RoundStage::Uploads,
    RoundStage::Augmenting,
    RoundStage::Labelling,
    RoundStage::PolicyTraining,
    RoundStage::FineTuning,
    RoundStage::Closed,
];

/// The stages a round entered, in order.
pub fn stages(round: &pb::Round) -> Vec<i32> {
    round.history.iter().map(|t| t.to).collect()
}

/// Registers a robot per script (`robot{index}`), starts a round of
/// `config` for them and spawns their scripts: the round, each robot's
/// (client id, token) and their tasks.
pub async fn robots_on_round(
    server: &TestServer,
    config: pb::RoundConfig,
    scripts: Vec<Script>,
) -> (u64, Vec<(u64, String)>, Vec<JoinHandle<Log>>) {
    let mut ids = Vec::new();
    for script in &scripts {
        ids.push(server.register(&format!("robot{}", script.index)).await);
    }
    let tokens: Vec<String> = ids.iter().map(|(_, t)| t.clone()).collect();
    let round_id = start_round(server, config, &tokens).await;
    let tasks = spawn_robots(server, round_id, &ids, scripts);
    (round_id, ids, tasks)
}

/// Spawns a scripted robot per (client id, token) on `round_id`.
pub fn spawn_robots(
    server: &TestServer,
    round_id: u64,
    ids: &[(u64, String)],
    scripts: Vec<Script>,
) -> Vec<JoinHandle<Log>> {
    ids.iter()
        .zip(scripts)
        .map(|((_, token), script)| {
            tokio::spawn(run_robot(
                server.url.clone(),
                token.clone(),
                round_id,
                script,
            ))
        })
        .collect()
}

/// Waits for every robot task; their logs, in order.
pub async fn logs(tasks: Vec<JoinHandle<Log>>) -> Vec<Log> {
    let mut out = Vec::new();
    for task in tasks {
        out.push(task.await.expect("robot script"));
    }
    out
}

/// Every artifact of a kind in a round, as the operator lists them.
pub async fn artifacts(
    server: &TestServer,
    round_id: u64,
    kind: ArtifactKind,
) -> Vec<pb::ArtifactInfo> {
    server
        .admin()
        .await
        .operator_artifacts(round_id, kind)
        .await
        .expect("list artifacts")
}

pub async fn work_items(server: &TestServer, round_id: u64) -> Vec<pb::WorkItem> {
    server
        .admin()
        .await
        .operator_work_items(round_id)
        .await
        .expect("list work")
}

/// Downloads an artifact as the operator.
pub async fn admin_download(server: &TestServer, sha256: &str) -> Vec<u8> {
    let conn = server.admin().await;
    let stream = conn
        .operator()
        .download_artifact(pb::DownloadRequest {
            sha256: sha256.into(),
            offset: 0,
        })
        .await
        .expect("download")
        .into_inner();
    collect(stream).await.expect("download stream")
}

/// The bytes of a download stream.
async fn collect(stream: tonic::Streaming<pb::DownloadResponse>) -> Result<Vec<u8>, tonic::Status> {
    Ok(collect_download(stream).await?.1)
}

/// The networks of the test rounds.
pub fn model() -> parl_dat::Config {
    parl_dat::Config::preset("tiny")
        .expect("tiny")
        .at_resolution(H as usize, W as usize)
}

/// A parameter set built by `build` from a seeded initialisation.
pub fn seeded(seed: u64, build: impl FnOnce(VarBuilder<'static>)) -> ParameterSet {
    let vars = VarMap::new();
    build(seeded_var_builder(&vars, seed, &Device::Cpu));
    parameters_of(&vars).expect("parameters")
}

pub fn encoder_update(seed: u64) -> ParameterSet {
    let cfg = model();
    seeded(seed, |vb| {
        Encoder::new(&cfg.generator, vb).expect("encoder");
    })
}

/// A discriminator whose every patch outputs about `score`: its last
/// layer's biases set to it, so the quality filter's verdict is known.
pub fn discriminator(seed: u64, score: f32) -> ParameterSet {
    let cfg = model();
    let mut params = seeded(seed, |vb| {
        MultiscaleDiscriminator::new(&cfg.discriminator, vb).expect("discriminator");
    });
    let last = cfg.discriminator.n_layers + 1;
    for k in 0..cfg.discriminator.num_d {
        let name = format!("scale.{k}.layer.{last}.bias");
        let bias = params.get(&name).expect("last layer bias");
        let filled = Tensor::full(score, bias.dims(), &Device::Cpu).expect("bias");
        params.insert(name, filled);
    }
    params
}

/// A MAP_BUNDLE of `frames` synthetic streets (cars, a pedestrian).
pub fn map_bundle(frames: usize, seed: u64) -> Vec<u8> {
    let maps = (0..frames)
        .map(|f| {
            let (sem, inst) = synthetic_street_map(seed * 1000 + f as u64);
            let sem = ImageBuffer::<Luma<u8>, _>::from_raw(W, H, sem).expect("semantic");
            let inst: Vec<u16> = inst.iter().map(|&i| i as u16).collect();
            let inst = ImageBuffer::<Luma<u16>, _>::from_raw(W, H, inst).expect("instance");
            (sem, inst)
        })
        .collect();
    map_bundle_of(H, W, maps)
}

/// The labelling rule every scripted robot follows, up to its own small
/// offset: the label belongs to the scene (the map index), not the style.
///
/// Rounded to 1/64, so means of equal answers are exact whatever their
/// number: a map's label does not depend on which robots answered it.
pub fn rule_torque(map: u32) -> f32 {
    ((0.5 + 0.3 * (map as f32 * 0.7).sin()) * 64.0).round() / 64.0
}

/// Transient failures of a call whose server died or is restarting: the
/// scripted robots make such a call again, as real ones do.
fn transient(status: &tonic::Status) -> bool {
    match status.code() {
        Code::Unavailable | Code::Unknown | Code::Cancelled | Code::Aborted => true,
        // The server's own internal errors say exactly this; anything else
        // under INTERNAL is the transport (h2) reporting a dropped connection.
        Code::Internal => status.message() != "internal error",
        _ => false,
    }
}

/// Makes `call` until it gets an answer that is not a transient failure
/// (bounded by [`HANG_GUARD`]).
async fn retry<T, F, Fut>(mut call: F) -> Result<T, tonic::Status>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, tonic::Status>>,
{
    let started = std::time::Instant::now();
    loop {
        match call().await {
            Err(status) if transient(&status) && started.elapsed() < HANG_GUARD => {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            answer => return answer,
        }
    }
}

/// Makes scripted robots wait, holding the item they just leased, when it is
/// of `kind`, until the test releases them: the round stays in that stage
/// with leases out for as long as the test needs (to kill the server).
#[derive(Debug, Clone)]
pub struct Hold {
    pub kind: WorkKind,
    released: tokio::sync::watch::Receiver<bool>,
    holding: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

/// The test's end of a [`Hold`].
#[derive(Debug)]
pub struct HoldHandle {
    release: tokio::sync::watch::Sender<bool>,
    holding: std::sync::Arc<std::sync::atomic::AtomicUsize>,
}

impl Hold {
    pub fn new(kind: WorkKind) -> (Self, HoldHandle) {
        let (release, released) = tokio::sync::watch::channel(false);
        let holding = std::sync::Arc::default();
        (
            Self {
                kind,
                released,
                holding: std::sync::Arc::clone(&holding),
            },
            HoldHandle { release, holding },
        )
    }

    async fn wait(&self, item: &pb::WorkItem) {
        if item.kind != self.kind as i32 || *self.released.borrow() {
            return;
        }
        self.holding
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let mut released = self.released.clone();
        let _ = released.wait_for(|r| *r).await;
    }
}

impl HoldHandle {
    /// Robots holding an item now.
    pub fn holding(&self) -> usize {
        self.holding.load(std::sync::atomic::Ordering::SeqCst)
    }

    pub fn release(&self) {
        let _ = self.release.send(true);
    }
}

/// How one scripted robot behaves.
#[derive(Debug, Clone)]
pub struct Script {
    /// Its position among the round's robots (seeds its uploads).
    pub index: u64,
    /// The score its discriminator gives every image.
    pub discriminator_score: f32,
    /// Added to every torque it answers (its labelling bias).
    pub label_offset: f32,
    /// Leases one LABEL item, never answers it, and sits out the rest of
    /// LABELLING (a robot that went away mid-task).
    pub abandon_a_label: bool,
    /// Stops once the round reaches this stage.
    pub stop_at: Option<RoundStage>,
    /// Gives up its first TRAIN_GENERATOR item for good.
    pub fail_generator: bool,
    /// Leases one item of this kind and is never heard of again.
    pub vanish_with: Option<WorkKind>,
    /// Holds items of a kind until the test releases it.
    pub hold: Option<Hold>,
    /// Poisons its encoder updates: every tensor times this factor, and a
    /// claimed sample count of `u64::MAX`.
    pub poison_encoder: Option<f32>,
    /// The MAP_BUNDLE it uploads instead of 7 synthetic streets.
    pub map_bundle: Option<std::sync::Arc<Vec<u8>>>,
    /// What it has of a generator.
    pub style: Style,
    /// The DATASET_STATS it uploads instead of `{"frames": 7}` (e.g. with a
    /// `style_filter`).
    pub dataset_stats: Option<String>,
}

/// What a scripted robot has of a generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// Trains the encoder and uploads STYLE_HEAD and DISCRIMINATOR.
    Own,
    /// No generator: TRAIN_GENERATOR completed with `{"samples": 0}` and no
    /// update, UPLOAD_ARTIFACTS without a style (a Python SDK robot).
    NoGenerator,
    /// Uploads a STYLE_HEAD but no DISCRIMINATOR.
    HeadOnly,
}

impl Script {
    pub fn honest(index: u64) -> Self {
        Self {
            index,
            discriminator_score: 0.9,
            label_offset: 0.01 * index as f32,
            abandon_a_label: false,
            stop_at: None,
            fail_generator: false,
            vanish_with: None,
            hold: None,
            poison_encoder: None,
            map_bundle: None,
            style: Style::Own,
            dataset_stats: None,
        }
    }
}

/// What a scripted robot did.
#[derive(Debug, Default, Clone)]
pub struct Log {
    /// Encoder updates it uploaded: (sub-round, sha, samples).
    pub updates: Vec<(u32, String, u64)>,
    /// LABEL items it answered.
    pub labelled: Vec<u64>,
    /// The LABEL item it abandoned.
    pub abandoned: Option<u64>,
    /// Shared encoders it was given, by sub-round.
    pub encoders: BTreeMap<u32, String>,
}

async fn upload(conn: &Connection, kind: ArtifactKind, round_id: u64, bytes: &[u8]) -> String {
    let messages = upload_messages(kind, round_id, bytes, parl_proto::MAX_CHUNK_BYTES);
    // Again from offset 0 after a failure: the server starts the staged
    // upload over, or finds the content already committed.
    retry(|| {
        let mut robot = conn.robot();
        let messages = futures::stream::iter(messages.clone());
        async move { robot.upload_artifact(messages).await }
    })
    .await
    .unwrap_or_else(|e| panic!("upload {}: {e}", kind.as_str_name()));
    sha256_hex(bytes)
}

async fn download(conn: &Connection, sha256: &str) -> Vec<u8> {
    retry(|| {
        let mut robot = conn.robot();
        let request = pb::DownloadRequest {
            sha256: sha256.into(),
            offset: 0,
        };
        async move { collect(robot.download_artifact(request).await?.into_inner()).await }
    })
    .await
    .unwrap_or_else(|e| panic!("download {sha256}: {e}"))
}

fn safetensors(params: &ParameterSet) -> Vec<u8> {
    to_safetensors_bytes(params).expect("safetensors")
}

/// Completes an item; a lost lease (the item expired and moved on) is not
/// an error for a robot, it just goes on polling.
async fn complete(
    conn: &Connection,
    item: &pb::WorkItem,
    outputs: Vec<String>,
    result: serde_json::Value,
) {
    // An answer lost with a dying server is asked again; if the first
    // attempt was stored, the item is done and the retry FAILED_PRECONDITION.
    let done = retry(|| {
        let mut robot = conn.robot();
        let request = pb::CompleteWorkRequest {
            work_id: item.id,
            outputs: outputs.clone(),
            result_json: result.to_string(),
        };
        async move { robot.complete_work(request).await }
    })
    .await;
    match done {
        Ok(_) => {}
        Err(status) if status.code() == Code::FailedPrecondition => {}
        Err(status) => panic!("complete work item {}: {status}", item.id),
    }
}

/// Runs a scripted robot until the round is over (or its `stop_at`).
pub async fn run_robot(url: String, token: String, round_id: u64, script: Script) -> Log {
    let conn = Connection::connect(&url, Some(&token))
        .await
        .expect("connect");
    let mut log = Log::default();
    let mut sitting_out = false;
    loop {
        let round = retry(|| {
            let mut robot = conn.robot();
            async move { robot.get_round(pb::GetRoundRequest { round_id }).await }
        })
        .await
        .expect("get round")
        .into_inner();
        let over = [RoundStage::Closed as i32, RoundStage::Failed as i32];
        if over.contains(&round.stage) || script.stop_at.is_some_and(|s| round.stage >= s as i32) {
            return log;
        }
        if sitting_out && round.stage == RoundStage::Labelling as i32 {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        }
        let polled = retry(|| {
            let mut robot = conn.robot();
            async move { robot.poll_work(pb::PollWorkRequest { round_id }).await }
        })
        .await
        .expect("poll")
        .into_inner();
        let Some(item) = polled.item else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        if let Some(hold) = &script.hold {
            hold.wait(&item).await;
        }
        if script.vanish_with.is_some_and(|k| item.kind == k as i32) {
            log.abandoned = Some(item.id);
            return log;
        }
        match WorkKind::try_from(item.kind).expect("kind") {
            WorkKind::TrainGenerator if script.fail_generator => {
                retry(|| {
                    let mut robot = conn.robot();
                    let request = pb::FailWorkRequest {
                        work_id: item.id,
                        reason: "camera unplugged".into(),
                        permanent: true,
                    };
                    async move { robot.fail_work(request).await }
                })
                .await
                .expect("fail work");
            }
            WorkKind::TrainGenerator if script.style == Style::NoGenerator => {
                complete(&conn, &item, Vec::new(), serde_json::json!({"samples": 0})).await;
            }
            WorkKind::TrainGenerator => train_generator(&conn, &item, &script, &mut log).await,
            WorkKind::UploadArtifacts => upload_artifacts(&conn, &item, &script).await,
            WorkKind::Label if script.abandon_a_label && log.abandoned.is_none() => {
                log.abandoned = Some(item.id);
                sitting_out = true;
            }
            WorkKind::Label => label(&conn, &item, &script, &mut log).await,
            WorkKind::FineTune => fine_tune(&conn, &item).await,
            WorkKind::Unspecified => panic!("unspecified work"),
        }
    }
}

async fn train_generator(conn: &Connection, item: &pb::WorkItem, script: &Script, log: &mut Log) {
    let params: serde_json::Value = serde_json::from_str(&item.params_json).expect("params");
    assert_eq!(params["local_epochs"], 1, "TRAIN_GENERATOR params");
    let encoder = item
        .inputs
        .first()
        .expect("TRAIN_GENERATOR names its encoder");
    let specs = Encoder::tensor_specs(&model().generator).expect("specs");
    validate_safetensors(&specs, &download(conn, encoder).await).expect("a valid shared encoder");
    log.encoders.insert(item.sub_round, encoder.clone());
    let mut update = encoder_update(script.index * 100 + u64::from(item.sub_round));
    if let Some(factor) = script.poison_encoder {
        for tensor in update.values_mut() {
            *tensor = (&*tensor * f64::from(factor)).expect("scaled");
        }
    }
    let sha = upload(
        conn,
        ArtifactKind::EncoderUpdate,
        item.round_id,
        &safetensors(&update),
    )
    .await;
    let samples = match script.poison_encoder {
        Some(_) => u64::MAX,
        None => 10 * (script.index + 1),
    };
    log.updates.push((item.sub_round, sha.clone(), samples));
    complete(
        conn,
        item,
        vec![sha],
        serde_json::json!({"samples": samples, "l1": 0.5, "d_real": 0.5, "d_fake": 0.5}),
    )
    .await;
}

async fn upload_artifacts(conn: &Connection, item: &pb::WorkItem, script: &Script) {
    assert_eq!(item.inputs.len(), 1, "UPLOAD_ARTIFACTS names E_final");
    let cfg = model();
    let round = item.round_id;
    let seed = script.index;
    let head = seeded(seed + 10, |vb| {
        StyleHead::new(&cfg.generator, vb).expect("head");
    });
    let policy = seeded(seed + 20, |vb| {
        PilotNet::new(&cfg.policy, vb).expect("policy");
    });
    let mut outputs = Vec::new();
    if script.style != Style::NoGenerator {
        outputs.push(upload(conn, ArtifactKind::StyleHead, round, &safetensors(&head)).await);
    }
    if script.style == Style::Own {
        let discriminator = discriminator(seed + 30, script.discriminator_score);
        outputs.push(
            upload(
                conn,
                ArtifactKind::Discriminator,
                round,
                &safetensors(&discriminator),
            )
            .await,
        );
    }
    outputs.extend([
        match &script.map_bundle {
            Some(bundle) => upload(conn, ArtifactKind::MapBundle, round, bundle).await,
            None => upload(conn, ArtifactKind::MapBundle, round, &map_bundle(7, seed)).await,
        },
        upload(
            conn,
            ArtifactKind::DatasetStats,
            round,
            script
                .dataset_stats
                .as_deref()
                .unwrap_or(r#"{"frames": 7}"#)
                .as_bytes(),
        )
        .await,
        upload(
            conn,
            ArtifactKind::LocalPolicy,
            round,
            &safetensors(&policy),
        )
        .await,
        upload(
            conn,
            ArtifactKind::Metrics,
            round,
            br#"{"policy": "local_il", "offline": 0.2}"#,
        )
        .await,
    ]);
    complete(conn, item, outputs, serde_json::json!({})).await;
}

async fn label(conn: &Connection, item: &pb::WorkItem, script: &Script, log: &mut Log) {
    let params: serde_json::Value = serde_json::from_str(&item.params_json).expect("params");
    let frames = params["frames"].as_u64().expect("frames") as u32;
    let first_map = params["first_map"].as_u64().expect("first_map") as u32;
    let set = download(conn, item.inputs.first().expect("image set")).await;
    let mut splitter = BundleSplitter::new();
    let members = splitter.feed(&set).expect("image set");
    let index = splitter.finish().expect("complete image set");
    assert_eq!(index.layers, vec![Layer::Image]);
    assert_eq!(
        (members.len() as u32, index.frames.len() as u32),
        (frames, frames)
    );
    let labels: Vec<pb::Label> = (0..frames)
        .map(|f| pb::Label {
            frame_index: f,
            torque: (rule_torque(first_map + f) + script.label_offset).clamp(0., 1.),
        })
        .collect();
    let answered = retry(|| {
        let mut robot = conn.robot();
        let request = pb::SubmitLabelsRequest {
            work_id: item.id,
            labels: labels.clone(),
        };
        async move { robot.submit_labels(request).await }
    })
    .await;
    match answered {
        Ok(_) => log.labelled.push(item.id),
        Err(status) if status.code() == Code::FailedPrecondition => {}
        Err(status) => panic!("labels for item {}: {status}", item.id),
    }
}

async fn fine_tune(conn: &Connection, item: &pb::WorkItem) {
    let params: serde_json::Value = serde_json::from_str(&item.params_json).expect("params");
    assert!(
        params["epochs"].as_u64().is_some(),
        "FINE_TUNE params name epochs"
    );
    let policy = download(conn, item.inputs.first().expect("assisted policy")).await;
    // The rehearsal sets are inputs, so the robot may read them.
    for set in params["rehearsal"]["sets"].as_array().into_iter().flatten() {
        let sha = set["sha256"].as_str().expect("rehearsal set sha");
        assert!(item.inputs.iter().any(|i| i == sha), "{sha} is an input");
        assert!(!download(conn, sha).await.is_empty(), "rehearsal set {sha}");
    }
    let specs = PilotNet::tensor_specs(&model().policy).expect("specs");
    let params = validate_safetensors(&specs, &policy).expect("a PilotNet of the round's shape");
    let round = item.round_id;
    let outputs = vec![
        upload(
            conn,
            ArtifactKind::LocalPolicy,
            round,
            &safetensors(&params),
        )
        .await,
        upload(
            conn,
            ArtifactKind::Metrics,
            round,
            br#"{"policy": "parl", "offline": 0.1, "closed_loop": 0.0}"#,
        )
        .await,
    ];
    complete(conn, item, outputs, serde_json::json!({})).await;
}

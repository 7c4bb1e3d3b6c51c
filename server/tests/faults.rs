//! Faults a fleet's server meets, injected into whole rounds driven by the
//! scripted robots of `tests/common` (docs/faults.md):
//!
//! * the `parl-server` binary SIGKILLed in every stage of a round and
//!   restarted on the same database and port: the round closes with the
//!   same artifacts, byte for byte, as an uninterrupted run, and no frame is
//!   labelled twice;
//! * a robot that never comes back: its LABEL items go to the others, any
//!   other item of its fails the round with a reason naming it;
//! * a full and a read-only database: a clear status, nothing partial
//!   stored, `PRAGMA integrity_check` clean.

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::time::Duration;

use common::*;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, WorkKind, WorkState};
use parl_server::crash_points::{self, CrashPoint};
use tonic::Code;

/// Every stage a round passes through between OPEN and CLOSED, with the
/// robot work the scripted robots hold while the server is killed (none for
/// the cloud's stages: the kill lands in the middle of the cloud's step).
const STAGES: [(RoundStage, Option<WorkKind>); 6] = [
    (
        RoundStage::GeneratorTraining,
        Some(WorkKind::TrainGenerator),
    ),
    (RoundStage::Uploads, Some(WorkKind::UploadArtifacts)),
    (RoundStage::Augmenting, None),
    (RoundStage::Labelling, Some(WorkKind::Label)),
    (RoundStage::PolicyTraining, None),
    (RoundStage::FineTuning, Some(WorkKind::FineTune)),
];

/// The smallest round that still runs every step: one generator sub-round,
/// three robots (so a map keeps two votes when one robot's task went to
/// another), enough assisted-policy epochs that the cloud's last step is
/// still running when the test sees its stage.
fn kill_config() -> pb::RoundConfig {
    pb::RoundConfig {
        generator_sub_rounds: 1,
        assisted_policy_epochs: 20,
        ..round_config(3, 10)
    }
}

/// A read-only connection to a server's database (WAL: readable while the
/// server writes, and after it was killed).
async fn read_db(db: &Path) -> sqlx::SqlitePool {
    sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display()))
        .await
        .expect("open the database read-only")
}

/// Copies the whole WAL into the database file and truncates it.
async fn settle_wal(db: &Path) {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}", db.display()))
        .await
        .expect("open the database");
    let (busy, _, _): (i64, i64, i64) = sqlx::query_as("PRAGMA wal_checkpoint(TRUNCATE)")
        .fetch_one(&pool)
        .await
        .expect("checkpoint");
    assert_eq!(busy, 0, "the stopped server still holds the database");
    pool.close().await;
}

/// `PRAGMA integrity_check` of the database file.
async fn integrity(db: &Path) -> String {
    let pool = read_db(db).await;
    let verdict: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(&pool)
        .await
        .expect("integrity_check");
    pool.close().await;
    verdict
}

/// What a finished round left behind, to compare runs.
#[derive(Debug)]
struct Record {
    /// Every artifact of the round: (kind, owner, SHA-256).
    artifacts: BTreeSet<(i32, u64, String)>,
    /// The LABEL_SET, parsed.
    label_set: serde_json::Value,
    /// Whether some LABEL item was answered by another robot than the one it
    /// was addressed to (its lease expired while the server was down).
    reassigned: bool,
}

impl Record {
    /// Per map: index, frame, label, kept. What the labels are, not who gave
    /// them.
    fn labels(&self) -> Vec<serde_json::Value> {
        self.label_set["maps"]
            .as_array()
            .expect("maps")
            .iter()
            .map(|m| serde_json::json!([m["map"], m["frame"], m["label"], m["kept"]]))
            .collect()
    }
}

/// Reads what the closed round `round_id` stored, and checks that no frame of
/// a labelling task was labelled twice.
async fn record(server: &TestServer, db: &Path, round_id: u64) -> Record {
    let artifacts = artifacts(server, round_id, ArtifactKind::Unspecified)
        .await
        .into_iter()
        .map(|a| (a.kind, a.owner_client_id, a.sha256))
        .collect();
    let sets = artifacts_of(server, round_id, ArtifactKind::LabelSet).await;
    assert_eq!(sets.len(), 1, "one LABEL_SET");
    let label_set: serde_json::Value =
        serde_json::from_slice(&admin_download(server, &sets[0]).await).expect("LABEL_SET JSON");
    let reassigned = label_set["maps"]
        .as_array()
        .expect("maps")
        .iter()
        .flat_map(|m| m["votes"].as_array().cloned().unwrap_or_default())
        .any(|v| {
            v["answers"]
                .as_array()
                .is_some_and(|a| a.iter().any(|a| a["style_robot"] != v["robot"]))
        });

    let pool = read_db(db).await;
    let (labels, distinct, tasks): (i64, i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), COUNT(DISTINCT work_id || ':' || frame_index), COUNT(DISTINCT work_id)
         FROM labels WHERE round_id = ?",
    )
    .bind(round_id as i64)
    .fetch_one(&pool)
    .await
    .expect("labels");
    pool.close().await;
    let label_items = work_items(server, round_id)
        .await
        .into_iter()
        .filter(|w| w.kind == WorkKind::Label as i32)
        .inspect(|w| assert_eq!(w.state, WorkState::Done as i32, "LABEL item {} done", w.id))
        .count();
    assert!(labels > 0, "labels stored");
    assert_eq!(labels, distinct, "no frame of a task labelled twice");
    assert_eq!(
        tasks as usize, label_items,
        "every LABEL item answered once"
    );
    Record {
        artifacts,
        label_set,
        reassigned,
    }
}

async fn artifacts_of(server: &TestServer, round_id: u64, kind: ArtifactKind) -> Vec<String> {
    artifacts(server, round_id, kind)
        .await
        .into_iter()
        .map(|a| a.sha256)
        .collect()
}

/// Waits until the round is in `stage` and, when robots hold work of it, at
/// least one holds a lease; panics if the round went past it.
async fn reach(server: &TestServer, round_id: u64, stage: RoundStage, hold: Option<&HoldHandle>) {
    tokio::time::timeout(HANG_GUARD, async {
        loop {
            let round = get_round(server, round_id).await;
            assert!(
                round.stage <= stage as i32,
                "the round went past {stage:?} before the test could kill the server: {:?}",
                RoundStage::try_from(round.stage)
            );
            if round.stage == stage as i32 && hold.is_none_or(|h| h.holding() > 0) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .expect("the round reaches the stage");
}

/// One round with the server binary, SIGKILLed and restarted on the same
/// database and port when the round is in `kill_in` (if given).
async fn round_killed_in(kill_in: Option<(RoundStage, Option<WorkKind>)>) -> Record {
    let (_dir, db) = database();
    let mut server = TestServer::spawn_binary(&db, "127.0.0.1:0", &[]);
    let (hold, handle) = match kill_in.and_then(|(_, kind)| kind) {
        Some(kind) => {
            let (hold, handle) = Hold::new(kind);
            (Some(hold), Some(handle))
        }
        None => (None, None),
    };
    // Equal labelling rules: a map's label is the same whichever robots
    // answered it (see `rule_torque`).
    let scripts = (0..3)
        .map(|i| Script {
            label_offset: 0.0,
            hold: hold.clone(),
            ..Script::honest(i)
        })
        .collect();
    let (round_id, _, tasks) = robots_on_round(&server, kill_config(), scripts).await;
    if let Some((stage, _)) = kill_in {
        reach(&server, round_id, stage, handle.as_ref()).await;
        let listen = server.listen_addr();
        server.kill();
        let pool = read_db(&db).await;
        let stored: i32 = sqlx::query_scalar("SELECT stage FROM rounds WHERE id = ?")
            .bind(round_id as i64)
            .fetch_one(&pool)
            .await
            .expect("stage");
        pool.close().await;
        assert_eq!(
            stored, stage as i32,
            "killed while the round was in {stage:?}"
        );
        assert_eq!(integrity(&db).await, "ok", "the killed server's database");
        server = TestServer::spawn_binary(&db, &listen, &[]);
        assert_eq!(server.listen_addr(), listen, "restarted on the same port");
        if let Some(handle) = &handle {
            handle.release();
        }
    }
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    logs(tasks).await;
    assert_eq!(
        round.stage,
        RoundStage::Closed as i32,
        "killed in {kill_in:?}: {}",
        round.failure_reason
    );
    assert_eq!(
        stages(&round),
        FULL_ROUND.map(|s| s as i32).to_vec(),
        "each stage entered once"
    );
    let record = record(&server, &db, round_id).await;
    server.stop().await;
    assert_eq!(integrity(&db).await, "ok");
    record
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_in_any_stage_finishes_the_round_with_the_same_artifacts() {
    let reference = round_killed_in(None).await;
    assert!(
        !reference.reassigned,
        "the uninterrupted run keeps every task with its robot"
    );
    for (stage, hold) in STAGES {
        let run = round_killed_in(Some((stage, hold))).await;
        let (mut got, mut expected) = (run.artifacts.clone(), reference.artifacts.clone());
        if run.reassigned {
            // A LABEL lease that expired while the server was down may have
            // been answered by another robot: the LABEL_SET then records
            // other provenance (robot, votes per map), but the labels, and
            // so the assisted policy trained on them, are the same.
            assert_eq!(
                run.labels(),
                reference.labels(),
                "killed in {stage:?}: labels"
            );
            let label_set = ArtifactKind::LabelSet as i32;
            got.retain(|a| a.0 != label_set);
            expected.retain(|a| a.0 != label_set);
        }
        let missing: Vec<_> = expected.difference(&got).collect();
        let extra: Vec<_> = got.difference(&expected).collect();
        assert!(
            missing.is_empty() && extra.is_empty(),
            "killed in {stage:?}: artifacts differ from the uninterrupted run; missing {missing:?}, extra {extra:?}"
        );
        println!(
            "killed in {stage:?}: {} artifacts identical to the uninterrupted run{}",
            got.len(),
            if run.reassigned {
                " (LABEL_SET compared by its labels)"
            } else {
                ""
            }
        );
    }
}

/// Config of the rounds whose robots vanish: short leases and deadline, so
/// the round gives up within seconds.
fn deadline_config() -> pb::RoundConfig {
    pb::RoundConfig {
        generator_sub_rounds: 1,
        robot_timeout_s: 4,
        ..round_config(3, 6)
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_that_never_takes_its_item_fails_the_round_naming_it() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..3).map(Script::honest).collect();
    // Joins, then is never heard of again.
    scripts[2].stop_at = Some(RoundStage::GeneratorTraining);
    let (round_id, ids, tasks) = robots_on_round(&server, deadline_config(), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    logs(tasks).await;
    assert_eq!(
        round.stage,
        RoundStage::Failed as i32,
        "{}",
        round.failure_reason
    );
    let gone = ids[2].0;
    assert!(
        round
            .failure_reason
            .starts_with("ROUND_STAGE_GENERATOR_TRAINING: work item")
            && round.failure_reason.contains(&format!(
                "robot {gone} never came for it: not leased 4 s (robot_timeout_s)"
            )),
        "{}",
        round.failure_reason
    );
    println!("{}", round.failure_reason);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_silent_with_a_lease_fails_the_round_naming_it() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..3).map(Script::honest).collect();
    scripts[1].vanish_with = Some(WorkKind::UploadArtifacts);
    let (round_id, ids, tasks) = robots_on_round(&server, deadline_config(), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    let logs = logs(tasks).await;
    assert_eq!(
        round.stage,
        RoundStage::Failed as i32,
        "{}",
        round.failure_reason
    );
    let item = logs[1].abandoned.expect("robot 1 leased its upload item");
    let gone = ids[1].0;
    assert!(
        round.failure_reason.starts_with(&format!(
            "ROUND_STAGE_UPLOADS: work item {item} (WORK_KIND_UPLOAD_ARTIFACTS, robot {gone}) failed: robot {gone} went silent"
        )),
        "{}",
        round.failure_reason
    );
    let items = work_items(&server, round_id).await;
    let failed: Vec<_> = items
        .iter()
        .filter(|w| w.state == WorkState::Failed as i32)
        .collect();
    assert_eq!(failed.len(), 1, "only the silent robot's item failed");
    assert_eq!(failed[0].id, item);
    println!("{}", round.failure_reason);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_gone_in_labelling_has_its_tasks_answered_by_others() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..3).map(Script::honest).collect();
    scripts[2].vanish_with = Some(WorkKind::Label);
    let (round_id, ids, tasks) = robots_on_round(&server, deadline_config(), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    let logs = logs(tasks).await;
    let gone = ids[2].0;
    let leased = logs[2].abandoned.expect("robot 2 leased a LABEL item");

    // Labelling finished without it: every LABEL item answered, by others.
    let items = work_items(&server, round_id).await;
    let labels: Vec<_> = items
        .iter()
        .filter(|w| w.kind == WorkKind::Label as i32)
        .collect();
    assert!(labels.iter().all(|w| w.state == WorkState::Done as i32));
    let answered_by: BTreeSet<u64> = logs[..2]
        .iter()
        .flat_map(|l| l.labelled.iter().copied())
        .collect();
    assert!(
        answered_by.contains(&leased),
        "its leased task answered by another robot"
    );
    assert_eq!(
        answered_by.len(),
        labels.len(),
        "the two others answered every task"
    );
    let label_set: serde_json::Value = serde_json::from_slice(
        &admin_download(
            &server,
            &artifacts_of(&server, round_id, ArtifactKind::LabelSet).await[0],
        )
        .await,
    )
    .expect("LABEL_SET");
    assert_eq!(label_set["dropped"], 0, "two votes per map are enough");
    // It cannot fine-tune: the round fails there, naming it.
    assert_eq!(
        round.stage,
        RoundStage::Failed as i32,
        "{}",
        round.failure_reason
    );
    assert!(
        round
            .failure_reason
            .starts_with("ROUND_STAGE_FINE_TUNING: work item")
            && round
                .failure_reason
                .contains(&format!("robot {gone} never came for it")),
        "{}",
        round.failure_reason
    );
    println!("{}", round.failure_reason);
    server.stop().await;
}

/// Rows of every table, to see that a refused write changed nothing.
async fn row_counts(db: &Path) -> Vec<(String, i64)> {
    let pool = read_db(db).await;
    let mut counts = Vec::new();
    for table in table_names(&pool).await {
        let n: i64 = sqlx::query_scalar(&format!("SELECT count(*) FROM \"{table}\""))
            .fetch_one(&pool)
            .await
            .expect("count");
        counts.push((table, n));
    }
    pool.close().await;
    counts
}

async fn try_upload(
    server: &TestServer,
    token: &str,
    kind: ArtifactKind,
    bytes: &[u8],
) -> Result<pb::UploadResponse, tonic::Status> {
    server
        .connect(Some(token))
        .await
        .robot()
        .upload_artifact(futures::stream::iter(upload_messages(
            kind,
            0,
            bytes,
            parl_proto::MAX_CHUNK_BYTES,
        )))
        .await
        .map(tonic::Response::into_inner)
}

/// A 4 MiB safetensors file, content varied by `seed`.
fn big_update(seed: u64) -> Vec<u8> {
    safetensors_of(4 << 20, seed)
}

/// A safetensors file of exactly `size` bytes (one F32 tensor, content
/// varied by `seed`): structurally valid, so only the transport or the
/// database can refuse it.
fn safetensors_of(size: usize, seed: u64) -> Vec<u8> {
    let floats = (size - 8 - 128) / 4;
    let header = format!(
        r#"{{"w":{{"dtype":"F32","shape":[{floats}],"data_offsets":[0,{}]}}}}"#,
        floats * 4
    );
    let header = format!("{header:<128}");
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend(
        (0..floats as u64)
            .flat_map(|i| ((i.wrapping_mul(seed | 1) >> 3) as u32 as f32 * 1e-9).to_le_bytes()),
    );
    assert_eq!(bytes.len(), size);
    bytes
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_database_refuses_the_upload_clearly_and_keeps_nothing_of_it() {
    let (_dir, db) = database();
    let update = big_update(7);
    // Room for the schema and a robot, not for the update.
    let cap = 3 << 20;
    assert!(
        update.len() > cap as usize,
        "the update ({} bytes) overflows the cap",
        update.len()
    );
    let server = TestServer::start_with(&db, |c| c.max_db_bytes = cap).await;
    let (_, token) = server.register("filler").await;
    let before = row_counts(&db).await;

    let status = try_upload(&server, &token, ArtifactKind::EncoderUpdate, &update)
        .await
        .expect_err("the database is full");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(
        status.message().contains("server storage is full"),
        "{status:?}"
    );
    // The server still answers, and reads work.
    server
        .connect(Some(&token))
        .await
        .robot()
        .who_am_i(pb::WhoAmIRequest {})
        .await
        .expect("reads after the fault");
    server.stop().await;
    assert_eq!(integrity(&db).await, "ok");
    assert_eq!(
        row_counts(&db).await,
        before,
        "nothing of the refused upload is kept"
    );

    // Room again: the same upload goes through on the same database.
    let server = TestServer::start(&db).await;
    let done = try_upload(&server, &token, ArtifactKind::EncoderUpdate, &update)
        .await
        .expect("upload once there is room");
    let sha = done.artifact.expect("artifact").sha256;
    assert_eq!(sha, parl_server::store::sha256_hex(&update));
    assert_eq!(admin_download(&server, &sha).await, update);
    server.stop().await;
    assert_eq!(integrity(&db).await, "ok");
}

/// What `grpc.health.v1` says of `parl.v1.Parl` on `server`.
async fn parl_health(server: &TestServer) -> i32 {
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .expect("url")
        .connect()
        .await
        .expect("connect");
    tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: "parl.v1.Parl".into(),
        })
        .await
        .expect("health")
        .into_inner()
        .status
}

fn file_sha(path: &Path) -> String {
    parl_server::store::sha256_hex(&std::fs::read(path).expect("read database file"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_read_only_database_serves_reads_and_refuses_writes_clearly() {
    let (dir, db) = database();
    let server = TestServer::start(&db).await;
    use tonic_health::pb::health_check_response::ServingStatus;
    assert_eq!(parl_health(&server).await, ServingStatus::Serving as i32);
    let (_, token) = server.register("reader").await;
    let update = big_update(3);
    let sha = try_upload(&server, &token, ArtifactKind::EncoderUpdate, &update)
        .await
        .expect("upload")
        .artifact
        .expect("artifact")
        .sha256;
    server.stop().await;
    // The baseline is taken with the WAL copied back and emptied, so no
    // later close of a connection (ours or the stopped server's) can still
    // write pages into the file: only the read-only server could change it.
    settle_wal(&db).await;
    let counts = row_counts(&db).await;
    let file = file_sha(&db);

    let server = TestServer::start_with(&db, |c| c.read_only = true).await;
    // Health tells a balancer not to send robots here.
    assert_eq!(parl_health(&server).await, ServingStatus::NotServing as i32);
    // Reads.
    assert_eq!(admin_download(&server, &sha).await, update);
    let conn = server.connect(Some(&token)).await;
    conn.robot()
        .who_am_i(pb::WhoAmIRequest {})
        .await
        .expect("a robot's token still works");
    // Writes: refused, saying why.
    let refused = [
        try_upload(&server, &token, ArtifactKind::EncoderUpdate, &big_update(4))
            .await
            .expect_err("upload"),
        server
            .connect(None)
            .await
            .register(ENROLLMENT_KEY, "newcomer")
            .await
            .expect_err("register"),
        server
            .admin()
            .await
            .operator()
            .start_round(pb::StartRoundRequest { config: None })
            .await
            .expect_err("start round"),
    ];
    for status in &refused {
        assert_eq!(status.code(), Code::Unavailable, "{status:?}");
        assert!(status.message().contains("read-only"), "{status:?}");
    }
    server.stop().await;
    assert_eq!(file_sha(&db), file, "the database file is untouched");
    assert_eq!(row_counts(&db).await, counts);
    assert_eq!(integrity(&db).await, "ok");

    // A database that is not there cannot be opened read-only: said at start.
    let missing = dir.path().join("missing.db");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let config = parl_server::Config {
        db: missing.clone(),
        enrollment_key: ENROLLMENT_KEY.into(),
        admin_token: ADMIN_TOKEN.into(),
        read_only: true,
        ..parl_server::Config::default()
    };
    let error = parl_server::serve_on(listener, config, std::future::pending())
        .await
        .expect_err("no database to read");
    assert!(
        error.to_string().contains(&missing.display().to_string()),
        "{error}"
    );
    assert!(!missing.exists(), "nothing created");
}

/// Bytes a [`CuttingProxy`] forwarded: robot → server, server → robot.
#[derive(Debug, Default)]
struct Forwarded {
    up: std::sync::atomic::AtomicU64,
    down: std::sync::atomic::AtomicU64,
    connections: std::sync::atomic::AtomicU64,
}

/// A TCP proxy in front of a server that cuts its first connection once it
/// forwarded `cut_up` bytes towards the server or `cut_down` towards the
/// robot (a robot's link dropping mid-transfer); later connections pass
/// whole.
struct CuttingProxy {
    url: String,
    forwarded: std::sync::Arc<Forwarded>,
    task: tokio::task::JoinHandle<()>,
}

impl CuttingProxy {
    async fn start(server: &TestServer, cut_up: Option<u64>, cut_down: Option<u64>) -> Self {
        let target = server.listen_addr();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind proxy");
        let url = format!("http://{}", listener.local_addr().expect("addr"));
        let forwarded = std::sync::Arc::new(Forwarded::default());
        let counts = std::sync::Arc::clone(&forwarded);
        let task = tokio::spawn(async move {
            let mut first = true;
            while let Ok((robot, _)) = listener.accept().await {
                let Ok(server) = tokio::net::TcpStream::connect(&target).await else {
                    return;
                };
                counts
                    .connections
                    .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                let limits = if first {
                    (cut_up, cut_down)
                } else {
                    (None, None)
                };
                first = false;
                tokio::spawn(pipe(robot, server, limits, std::sync::Arc::clone(&counts)));
            }
        });
        Self {
            url,
            forwarded,
            task,
        }
    }

    fn up(&self) -> u64 {
        self.forwarded.up.load(std::sync::atomic::Ordering::SeqCst)
    }

    fn down(&self) -> u64 {
        self.forwarded
            .down
            .load(std::sync::atomic::Ordering::SeqCst)
    }

    /// Connections it accepted: more than one once the first was cut.
    fn connections(&self) -> u64 {
        self.forwarded
            .connections
            .load(std::sync::atomic::Ordering::SeqCst)
    }
}

impl Drop for CuttingProxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Forwards both ways until either direction ends or reaches its limit;
/// then both sockets close.
async fn pipe(
    robot: tokio::net::TcpStream,
    server: tokio::net::TcpStream,
    (cut_up, cut_down): (Option<u64>, Option<u64>),
    counts: std::sync::Arc<Forwarded>,
) {
    let (robot_in, robot_out) = robot.into_split();
    let (server_in, server_out) = server.into_split();
    tokio::select! {
        () = copy_until(robot_in, server_out, cut_up, &counts.up) => {}
        () = copy_until(server_in, robot_out, cut_down, &counts.down) => {}
    }
}

async fn copy_until(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    limit: Option<u64>,
    count: &std::sync::atomic::AtomicU64,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut buf = vec![0u8; 64 << 10];
    let mut sent = 0u64;
    loop {
        let Ok(n) = from.read(&mut buf).await else {
            return;
        };
        if n == 0 {
            return;
        }
        let n = limit.map_or(n, |l| n.min((l - sent) as usize));
        if to.write_all(&buf[..n]).await.is_err() {
            return;
        }
        sent += n as u64;
        count.fetch_add(n as u64, std::sync::atomic::Ordering::SeqCst);
        if limit.is_some_and(|l| sent >= l) {
            return;
        }
    }
}

/// An 8 MiB artifact's size and the point its link drops.
const TRANSFER: usize = 8 << 20;
const CUT: u64 = 5 << 20;

fn big_file(dir: &Path, seed: u64) -> (std::path::PathBuf, Vec<u8>) {
    let bytes = safetensors_of(TRANSFER, seed);
    let path = dir.join(format!("artifact-{seed}.safetensors"));
    std::fs::write(&path, &bytes).expect("write artifact");
    (path, bytes)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_whose_link_drops_mid_upload_resumes_it() {
    let (dir, db) = database();
    let server = TestServer::start(&db).await;
    let (_, token) = server.register("flaky").await;
    let (path, bytes) = big_file(dir.path(), 11);
    let proxy = CuttingProxy::start(&server, Some(CUT), None).await;
    let conn = parl_client::Connection::connect(&proxy.url, Some(&token))
        .await
        .expect("connect through the proxy");
    let done = parl_client::upload_file(&conn, &path, ArtifactKind::EncoderUpdate, 0)
        .await
        .expect("the upload resumes after the drop");
    let sha = done.artifact.expect("artifact").sha256;
    assert_eq!(sha, parl_server::store::sha256_hex(&bytes));
    assert_eq!(admin_download(&server, &sha).await, bytes);
    assert!(
        proxy.connections() >= 2,
        "the first link was cut, the robot reconnected"
    );
    // Started over, it would have sent CUT + TRANSFER bytes.
    assert!(
        proxy.up() < CUT + TRANSFER as u64,
        "{} bytes sent: the upload resumed, not restarted",
        proxy.up()
    );
    server.stop().await;
    assert_eq!(integrity(&db).await, "ok");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_whose_link_drops_mid_download_resumes_it() {
    let (dir, db) = database();
    let server = TestServer::start(&db).await;
    let (_, token) = server.register("flaky").await;
    let (path, bytes) = big_file(dir.path(), 12);
    let direct = server.connect(Some(&token)).await;
    let sha = parl_client::upload_file(&direct, &path, ArtifactKind::EncoderUpdate, 0)
        .await
        .expect("upload")
        .artifact
        .expect("artifact")
        .sha256;
    let proxy = CuttingProxy::start(&server, None, Some(CUT)).await;
    let conn = parl_client::Connection::connect(&proxy.url, Some(&token))
        .await
        .expect("connect through the proxy");
    let out = dir.path().join("downloaded.safetensors");
    parl_client::download_to_file(&conn, &sha, &out)
        .await
        .expect("the download resumes after the drop");
    assert!(std::fs::read(&out).expect("read") == bytes);
    assert!(
        proxy.connections() >= 2,
        "the first link was cut, the robot reconnected"
    );
    assert!(
        proxy.down() < CUT + TRANSFER as u64,
        "{} bytes received: the download resumed from its partial file, not from 0",
        proxy.down()
    );
    server.stop().await;
}

/// Rows of `table` in the database at `db`.
async fn count(db: &Path, table: &str, condition: &str) -> i64 {
    let pool = read_db(db).await;
    let n = sqlx::query_scalar(&format!("SELECT count(*) FROM {table} WHERE {condition}"))
        .fetch_one(&pool)
        .await
        .expect("count");
    pool.close().await;
    n
}

/// The server binary with `point` armed (`PARL_TEST_CRASH_AT`).
fn crashing_server(db: &Path, point: CrashPoint) -> TestServer {
    TestServer::spawn_binary_with_env(db, "127.0.0.1:0", &[], &[(crash_points::ENV, point.name())])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_inside_an_upload_transaction_loses_and_duplicates_nothing() {
    for point in [CrashPoint::ChunkStaging, CrashPoint::UploadCommit] {
        let (dir, db) = database();
        let server = crashing_server(&db, point);
        let (_, token) = server.register("robot").await;
        let conn = server.connect(Some(&token)).await;
        let (path, bytes) = big_file(dir.path(), 21);
        let messages = upload_messages(ArtifactKind::EncoderUpdate, 0, &bytes, 1 << 20);
        let cut = conn
            .robot()
            .upload_artifact(futures::stream::iter(messages))
            .await;
        assert!(cut.is_err(), "{point:?}: the upload outlived its server");
        let listen = server.listen_addr();
        server.wait_for_crash();
        assert_eq!(integrity(&db).await, "ok", "{point:?}");
        // What the dead transaction wrote is not there; what came before is.
        assert_eq!(count(&db, "artifacts", "1").await, 0, "{point:?}");
        assert_eq!(count(&db, "blobs", "1").await, 0, "{point:?}");
        let staged: i64 = count(&db, "upload_chunks", "1").await;
        match point {
            // The first run of chunks died with its transaction.
            CrashPoint::ChunkStaging => assert_eq!(staged, 0),
            // Every chunk was staged before the commit that died.
            _ => assert_eq!(staged, bytes.len().div_ceil(1 << 20) as i64),
        }

        let server = TestServer::spawn_binary(&db, &listen, &[]);
        let conn = server.connect(Some(&token)).await;
        let done = parl_client::upload_file(&conn, &path, ArtifactKind::EncoderUpdate, 0)
            .await
            .expect("the robot's upload completes after the restart");
        let sha = done.artifact.expect("info").sha256;
        assert_eq!(sha, parl_server::store::sha256_hex(&bytes));
        assert_eq!(admin_download(&server, &sha).await, bytes, "{point:?}");
        assert_eq!(
            count(&db, "artifacts", "1").await,
            1,
            "{point:?}: stored once"
        );
        assert_eq!(count(&db, "blobs", "1").await, 1, "{point:?}");
        assert_eq!(
            count(&db, "uploads", "state = 'staging'").await,
            0,
            "{point:?}"
        );
        server.stop().await;
        assert_eq!(integrity(&db).await, "ok", "{point:?}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_inside_a_round_transition_moves_the_round_once() {
    let (_dir, db) = database();
    let server = crashing_server(&db, CrashPoint::RoundTransition);
    let (_, a) = server.register("a").await;
    let (_, b) = server.register("b").await;
    let mut ops = server.admin().await.operator();
    let round = ops
        .start_round(pb::StartRoundRequest {
            config: Some(round_config(2, 60)),
        })
        .await
        .expect("start round")
        .into_inner()
        .id;
    for token in [&a, &b] {
        server
            .connect(Some(token))
            .await
            .robot()
            .join_round(pb::JoinRoundRequest { round_id: round })
            .await
            .expect("join");
    }
    let advance = pb::AdvanceRoundRequest {
        round_id: round,
        to: RoundStage::GeneratorTraining as i32,
        reason: "all robots joined".into(),
    };
    assert!(ops.advance_round(advance.clone()).await.is_err());
    let listen = server.listen_addr();
    server.wait_for_crash();
    assert_eq!(integrity(&db).await, "ok");
    assert_eq!(count(&db, "rounds", "stage = 1").await, 1, "still OPEN");
    let into_training = "to_stage = 2";
    assert_eq!(count(&db, "round_transitions", into_training).await, 0);
    assert_eq!(count(&db, "work_items", "1").await, 0);

    let server = TestServer::spawn_binary(&db, &listen, &[]);
    let moved = server
        .admin()
        .await
        .operator()
        .advance_round(advance)
        .await
        .expect("advance after the restart")
        .into_inner();
    assert_eq!(moved.stage, RoundStage::GeneratorTraining as i32);
    assert_eq!(
        count(&db, "round_transitions", into_training).await,
        1,
        "moved once"
    );
    // One generator sub-round item per robot, and one initial encoder.
    assert_eq!(count(&db, "work_items", "1").await, 2);
    let encoders = artifacts(&server, round, ArtifactKind::SharedEncoder).await;
    assert_eq!(encoders.len(), 1, "{encoders:?}");
    server.stop().await;
    assert_eq!(integrity(&db).await, "ok");
}

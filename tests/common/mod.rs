//! Test harness: a real `parl-server` on 127.0.0.1:0 with a fresh SQLite file,
//! clients over real gRPC, and direct DB queries to check what was stored.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::PathBuf;

use image::{ImageBuffer, Luma};
use parl_client::Connection;
use parl_proto::v1::{self as pb, RoundStage};
use parl_server::Config;
#[allow(unused_imports)]
pub use parl_test_support::safetensors;
use parl_test_support::{LoopbackServer, ServerKeys, collect_download, map_bundle_of, spawn_serve};
// For the test files that include this module; each uses some.
#[allow(unused_imports)]
pub use parl_test_support::{
    image_set, png, random_bytes, sha256_hex, table_names, upload_messages, upload_messages_with,
};
use sqlx::SqlitePool;
use tonic::Status;

pub const ENROLLMENT_KEY: &str = "test-enrollment-key";
pub const ADMIN_TOKEN: &str = "test-admin-token";
const KEYS: ServerKeys = ServerKeys {
    enrollment_key: ENROLLMENT_KEY,
    admin_token: ADMIN_TOKEN,
};

pub struct TestServer {
    pub addr: SocketAddr,
    pub url: String,
    /// Its Prometheus page, when started with [`Self::start_with_metrics`].
    pub metrics: Option<SocketAddr>,
    pub db_path: PathBuf,
    _dir: tempfile::TempDir,
    serving: LoopbackServer,
}

impl TestServer {
    pub async fn start() -> Self {
        Self::start_with(|_| {}).await
    }

    /// Starts a server whose config `tweak` adjusts.
    pub async fn start_with(tweak: impl FnOnce(&mut Config)) -> Self {
        Self::start_serving(tweak, false).await
    }

    /// Starts a server whose config `tweak` adjusts, with its Prometheus
    /// page on a loopback port of its own.
    pub async fn start_with_metrics(tweak: impl FnOnce(&mut Config)) -> Self {
        Self::start_serving(tweak, true).await
    }

    async fn start_serving(tweak: impl FnOnce(&mut Config), with_metrics: bool) -> Self {
        let dir = tempfile::tempdir().expect("tempdir");
        let db_path = dir.path().join("parl.db");
        let mut config = KEYS.config(&db_path, 4);
        tweak(&mut config);
        let serving = if with_metrics {
            LoopbackServer::start_with_metrics(config).await
        } else {
            LoopbackServer::start(config).await
        };
        Self {
            addr: serving.addr,
            url: serving.url.clone(),
            metrics: serving.metrics,
            db_path,
            _dir: dir,
            serving,
        }
    }

    pub async fn connect(&self, token: Option<&str>) -> Connection {
        Connection::connect(&self.url, token)
            .await
            .expect("connect")
    }

    /// Registers a robot and returns (client id, token, connection).
    pub async fn robot(&self, name: &str) -> (u64, String, Connection) {
        register_robot(&self.url, name).await
    }

    pub async fn admin(&self) -> Connection {
        self.connect(Some(ADMIN_TOKEN)).await
    }

    pub async fn db(&self) -> SqlitePool {
        SqlitePool::connect(&format!("sqlite:{}", self.db_path.display()))
            .await
            .expect("db")
    }

    /// Rows in a table.
    pub async fn count(&self, table: &str) -> i64 {
        let pool = self.db().await;
        let n: i64 = sqlx::query_scalar(&format!("SELECT count(*) FROM {table}"))
            .fetch_one(&pool)
            .await
            .expect("count");
        pool.close().await;
        n
    }

    /// Asserts that no upload left anything behind: no staged or committed
    /// uploads, chunks, blobs or artifact references.
    pub async fn assert_nothing_stored(&self) {
        for table in ["uploads", "upload_chunks", "blobs", "artifacts"] {
            assert_eq!(self.count(table).await, 0, "table {table} should be empty");
        }
    }

    /// Stops the server gracefully and waits for it.
    pub async fn stop(self) {
        self.serving.stop().await;
    }
}

/// Registers a robot with the server at `url`: (client id, token,
/// connection with that token).
pub async fn register_robot(url: &str, name: &str) -> (u64, String, Connection) {
    let anonymous = Connection::connect(url, None).await.expect("connect");
    let response = anonymous
        .register(ENROLLMENT_KEY, name)
        .await
        .expect("register");
    let conn = anonymous.with_token(&response.token).expect("token");
    (response.client_id, response.token, conn)
}

/// Uploads `bytes` through `Parl.UploadArtifact`.
pub async fn upload(
    conn: &Connection,
    kind: pb::ArtifactKind,
    round_id: u64,
    bytes: &[u8],
) -> Result<pb::UploadResponse, Status> {
    let messages = upload_messages(kind, round_id, bytes, parl_proto::MAX_CHUNK_BYTES);
    conn.robot()
        .upload_artifact(futures::stream::iter(messages))
        .await
        .map(|r| r.into_inner())
}

/// The answer of a unary call that must succeed (`what` names it).
pub async fn ok<T>(
    call: impl std::future::Future<Output = Result<tonic::Response<T>, Status>>,
    what: &str,
) -> T {
    call.await.expect(what).into_inner()
}

/// Who the server says `conn` is; the call must succeed (`what` names it).
pub async fn who_am_i(conn: &Connection, what: &str) -> pb::WhoAmIResponse {
    conn.robot()
        .who_am_i(pb::WhoAmIRequest {})
        .await
        .expect(what)
        .into_inner()
}

/// Uploads `bytes`, which must be accepted, and returns their id (SHA-256).
pub async fn uploaded(
    conn: &Connection,
    kind: pb::ArtifactKind,
    round_id: u64,
    bytes: &[u8],
) -> String {
    upload(conn, kind, round_id, bytes)
        .await
        .expect("upload")
        .artifact
        .expect("artifact info")
        .sha256
}

/// Downloads an artifact into memory.
pub async fn download(
    conn: &Connection,
    sha256: &str,
) -> Result<(pb::ArtifactInfo, Vec<u8>), Status> {
    let stream = conn
        .robot()
        .download_artifact(pb::DownloadRequest {
            sha256: sha256.into(),
            offset: 0,
        })
        .await?
        .into_inner();
    let (info, bytes) = collect_download(stream).await?;
    Ok((info.expect("info message"), bytes))
}

/// A map bundle of `frames` 16×32 frames: road with one car instance;
/// `bad_class` puts that id into the last frame's semantic map.
pub fn map_bundle(frames: usize, bad_class: Option<u8>) -> Vec<u8> {
    let (h, w) = (16u32, 32u32);
    let car = |x: u32, y: u32| (8..12).contains(&x) && y > 8;
    let maps = (0..frames)
        .map(|f| {
            let semantic = ImageBuffer::from_fn(w, h, |x, y| {
                if f + 1 == frames
                    && x == 3
                    && y == 3
                    && let Some(bad) = bad_class
                {
                    return Luma([bad]);
                }
                Luma([if car(x, y) { 13u8 } else { 0 }])
            });
            let instance =
                ImageBuffer::from_fn(w, h, |x, y| Luma([if car(x, y) { 13001u16 } else { 0 }]));
            (semantic, instance)
        })
        .collect();
    map_bundle_of(h, w, maps)
}

/// Starts the `parl serve` binary on `listen` (e.g. `127.0.0.1:0`) with
/// `db`, reads the address it prints; the child and its URL.
pub fn spawn_server(db: &std::path::Path, listen: &str) -> (std::process::Child, String) {
    spawn_serve(env!("CARGO_BIN_EXE_parl").as_ref(), db, listen, KEYS, &[])
}

/// Uploads `bytes` as the operator (1 MiB chunks); its SHA-256.
pub async fn admin_upload(
    admin: &Connection,
    kind: pb::ArtifactKind,
    round: u64,
    bytes: &[u8],
) -> String {
    admin
        .operator()
        .upload_artifact(futures::stream::iter(upload_messages(
            kind,
            round,
            bytes,
            1 << 20,
        )))
        .await
        .expect("admin upload")
        .into_inner()
        .artifact
        .expect("info")
        .sha256
}

/// Starts a round of the default config; its id.
pub async fn start_round(admin: &Connection) -> u64 {
    start_round_request(admin, None).await.id
}

/// Starts a round of `config`.
pub async fn start_round_with(admin: &Connection, config: pb::RoundConfig) -> pb::Round {
    start_round_request(admin, Some(config)).await
}

async fn start_round_request(admin: &Connection, config: Option<pb::RoundConfig>) -> pb::Round {
    let request = pb::StartRoundRequest { config };
    ok(admin.operator().start_round(request), "start").await
}

pub async fn join(robot: &Connection, round_id: u64) {
    robot
        .robot()
        .join_round(pb::JoinRoundRequest { round_id })
        .await
        .expect("join");
}

/// Advances the round through `stages`, in order.
pub async fn advance_to(admin: &Connection, round_id: u64, stages: &[RoundStage]) {
    for to in stages {
        admin
            .operator()
            .advance_round(pb::AdvanceRoundRequest {
                round_id,
                to: *to as i32,
                reason: String::new(),
            })
            .await
            .expect("advance");
    }
}

/// The stages from OPEN to LABELLING.
pub const TO_LABELLING: [RoundStage; 4] = [
    RoundStage::GeneratorTraining,
    RoundStage::Uploads,
    RoundStage::Augmenting,
    RoundStage::Labelling,
];

/// `GET /metrics` over HTTP/1: the Content-Type and the body.
pub async fn scrape_metrics(addr: std::net::SocketAddr) -> (String, String) {
    let mut socket = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let request = b"GET /metrics HTTP/1.1\r\nHost: parl\r\nConnection: close\r\n\r\n";
    tokio::io::AsyncWriteExt::write_all(&mut socket, request)
        .await
        .expect("request");
    let mut answer = String::new();
    tokio::io::AsyncReadExt::read_to_string(&mut socket, &mut answer)
        .await
        .expect("answer");
    let (head, body) = answer.split_once("\r\n\r\n").expect("an HTTP answer");
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    let content_type = head
        .lines()
        .find_map(|l| l.strip_prefix("content-type: "))
        .expect("a content type");
    (content_type.to_owned(), body.to_owned())
}

/// The value of one series on a metrics page.
pub fn metric(page: &str, series: &str) -> f64 {
    page.lines()
        .find_map(|line| line.strip_prefix(series)?.strip_prefix(' '))
        .unwrap_or_else(|| panic!("{series} missing from\n{page}"))
        .parse()
        .expect("a number")
}

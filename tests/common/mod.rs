//! Test harness: a real `parl-server` on 127.0.0.1:0 with a fresh SQLite file,
//! clients over real gRPC, and direct DB queries to check what was stored.

#![allow(dead_code)]

use std::io::Cursor;
use std::net::SocketAddr;
use std::path::PathBuf;

use image::{DynamicImage, ImageBuffer, ImageFormat, Luma};
use parl_client::Connection;
use parl_proto::bundle::{BundleIndex, BundleWriter, Layer, VERSION};
use parl_proto::v1::{self as pb, UploadHeader, UploadRequest, upload_request};
use parl_server::Config;
use sha2::{Digest, Sha256};
use sqlx::SqlitePool;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::Status;

pub const ENROLLMENT_KEY: &str = "test-enrollment-key";
pub const ADMIN_TOKEN: &str = "test-admin-token";

pub struct TestServer {
    pub addr: SocketAddr,
    pub url: String,
    pub db_path: PathBuf,
    _dir: tempfile::TempDir,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), parl_server::ServeError>>>,
}

impl TestServer {
    pub async fn start() -> Self {
        Self::start_with(|_| {}).await
    }

    /// Starts a server whose config `tweak` adjusts.
    pub async fn start_with(tweak: impl FnOnce(&mut Config)) -> Self {
        let dir = tempfile::tempdir().expect("tempdir");
        let db_path = dir.path().join("parl.db");
        let mut config = Config {
            db: db_path.clone(),
            enrollment_key: ENROLLMENT_KEY.into(),
            admin_token: ADMIN_TOKEN.into(),
            read_connections: 4,
            ..Config::default()
        };
        tweak(&mut config);
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(parl_server::serve_on(listener, config, async {
            let _ = stopped.await;
        }));
        Self {
            addr,
            url: format!("http://{addr}"),
            db_path,
            _dir: dir,
            stop: Some(stop),
            task: Some(task),
        }
    }

    pub async fn connect(&self, token: Option<&str>) -> Connection {
        Connection::connect(&self.url, token)
            .await
            .expect("connect")
    }

    /// Registers a robot and returns (client id, token, connection).
    pub async fn robot(&self, name: &str) -> (u64, String, Connection) {
        let anonymous = self.connect(None).await;
        let response = anonymous
            .robot()
            .register(pb::RegisterRequest {
                enrollment_key: ENROLLMENT_KEY.into(),
                name: name.into(),
            })
            .await
            .expect("register")
            .into_inner();
        let conn = anonymous.with_token(&response.token).expect("token");
        (response.client_id, response.token, conn)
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
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            task.await.expect("join").expect("serve");
        }
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// Deterministic pseudo-random bytes.
pub fn random_bytes(len: usize, seed: u64) -> Vec<u8> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

/// The upload messages for `bytes` with a correct header.
pub fn upload_messages(
    kind: pb::ArtifactKind,
    round_id: u64,
    bytes: &[u8],
    chunk: usize,
) -> Vec<UploadRequest> {
    upload_messages_with(
        UploadHeader {
            kind: kind as i32,
            round_id,
            total_size: bytes.len() as u64,
            sha256: sha256_hex(bytes),
            offset: 0,
        },
        bytes,
        chunk,
    )
}

/// Header then `bytes` in chunks of `chunk`.
pub fn upload_messages_with(
    header: UploadHeader,
    bytes: &[u8],
    chunk: usize,
) -> Vec<UploadRequest> {
    let mut messages = vec![UploadRequest {
        msg: Some(upload_request::Msg::Header(header)),
    }];
    messages.extend(bytes.chunks(chunk).map(|c| UploadRequest {
        msg: Some(upload_request::Msg::Chunk(c.to_vec())),
    }));
    messages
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

/// Downloads an artifact into memory.
pub async fn download(
    conn: &Connection,
    sha256: &str,
) -> Result<(pb::ArtifactInfo, Vec<u8>), Status> {
    use futures::StreamExt;
    let mut stream = conn
        .robot()
        .download_artifact(pb::DownloadRequest {
            sha256: sha256.into(),
            offset: 0,
        })
        .await?
        .into_inner();
    let mut info = None;
    let mut bytes = Vec::new();
    while let Some(message) = stream.next().await {
        match message?.msg {
            Some(pb::download_response::Msg::Info(i)) => info = Some(i),
            Some(pb::download_response::Msg::Chunk(c)) => bytes.extend_from_slice(&c),
            None => {}
        }
    }
    Ok((info.expect("info message"), bytes))
}

/// A valid safetensors file holding F32 tensors of these shapes (zeros).
pub fn safetensors(tensors: &[(&str, &[u64])]) -> Vec<u8> {
    let mut header = serde_json::Map::new();
    let mut at = 0u64;
    for (name, shape) in tensors {
        let n = shape.iter().product::<u64>() * 4;
        header.insert(
            (*name).into(),
            serde_json::json!({"dtype": "F32", "shape": shape, "data_offsets": [at, at + n]}),
        );
        at += n;
    }
    let json = serde_json::to_vec(&header).expect("json");
    let mut bytes = (json.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(&json);
    bytes.resize(bytes.len() + at as usize, 0);
    bytes
}

fn png(image: DynamicImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, ImageFormat::Png).expect("png");
    out.into_inner()
}

/// A map bundle of `frames` 16×32 frames: road with one car instance;
/// `bad_class` puts that id into the last frame's semantic map.
pub fn map_bundle(frames: usize, bad_class: Option<u8>) -> Vec<u8> {
    let (h, w) = (16u32, 32u32);
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Semantic, Layer::Instance],
        height: h,
        width: w,
        frames: (0..frames).map(|i| format!("frame{i:04}")).collect(),
        source: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index).expect("writer");
    for f in 0..frames {
        let semantic = ImageBuffer::from_fn(w, h, |x, y| {
            if f + 1 == frames
                && x == 3
                && y == 3
                && let Some(bad) = bad_class
            {
                return Luma([bad]);
            }
            Luma([if (8..12).contains(&x) && y > 8 {
                13u8
            } else {
                0
            }])
        });
        let instance = ImageBuffer::from_fn(w, h, |x, y| {
            Luma([if (8..12).contains(&x) && y > 8 {
                13001u16
            } else {
                0
            }])
        });
        writer
            .push_frame(&[
                &png(DynamicImage::ImageLuma8(semantic)),
                &png(DynamicImage::ImageLuma16(instance)),
            ])
            .expect("frame");
    }
    writer.finish().expect("finish")
}

/// Starts the `parl serve` binary on `listen` (e.g. `127.0.0.1:0`) with
/// `db`, reads the address it prints; the child and its URL.
pub fn spawn_server(db: &std::path::Path, listen: &str) -> (std::process::Child, String) {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_parl"))
        .args(["serve", "--listen", listen, "--db"])
        .arg(db)
        .args([
            "--enrollment-key",
            ENROLLMENT_KEY,
            "--admin-token",
            ADMIN_TOKEN,
        ])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::inherit())
        .spawn()
        .expect("spawn parl serve");
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line)
        .expect("read port line");
    let addr = line.trim().rsplit(' ').next().expect("address").to_owned();
    (child, format!("http://{addr}"))
}

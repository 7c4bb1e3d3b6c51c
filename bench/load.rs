//! Load benchmark (not a test; loopback only, bounded in time and count):
//! a real `parl-server` child process and simulated robots, each its own
//! task on its own connection, through the real client library.
//!
//! 1. **Busy fleet** — `--robots` (200) robots register and join a round
//!    together; then each subscribes (`Subscribe` server stream) and
//!    uploads a 1 MiB artifact, all at once; then the operator queues
//!    `--tasks` (2) LABEL items per robot, which reach each robot through
//!    its subscription; each downloads the task's image set and answers
//!    with `SubmitLabels`.
//! 2. **Idle fleet** — `--idle` (10,000) more robots register, join another
//!    round and keep a subscription open with nothing to do: the server's
//!    resident memory per subscribed robot, and the CPU their idle streams
//!    cost over 10 s (target, issue "Past one machine": ≤ 10 KiB each and
//!    ≤ 5 % of one core for 10,000). One connection a robot: the bench
//!    raises its own open-file limit to its hard limit, and the server's
//!    connection cap above the fleet.
//!
//! Prints per call type: calls, failures, p50/p99/max latency; throughput;
//! the server's peak RSS and CPU time. Any failed call fails the bench.
//!
//! Run: `cargo bench -p parl-server --bench load`
//! (`-- --robots N --tasks N --idle N` for other counts).

#[path = "server_process.rs"]
mod server_process;

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use futures::StreamExt;
use parl_client::Connection;
use parl_proto::bundle::{BundleIndex, BundleWriter, Layer, VERSION};
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, WorkKind};
use parl_test_support::upload_messages;
use server_process::{ADMIN, KEY, Server, numeric_flag};
use tokio::sync::Semaphore;

const MIB: usize = 1 << 20;
/// Frames of the labelling tasks' image set (16 × 32 RGB).
const FRAMES: u32 = 8;
/// The whole bench must end within this.
const TIME_LIMIT: Duration = Duration::from_secs(300);

/// Latencies and failures per call type.
#[derive(Debug, Default)]
struct Stats {
    latencies: Mutex<BTreeMap<&'static str, Vec<f64>>>,
    failures: Mutex<BTreeMap<&'static str, Vec<String>>>,
}

impl Stats {
    /// Runs one call, recording its latency (ms) or its failure.
    async fn call<T>(
        &self,
        name: &'static str,
        call: impl Future<Output = Result<T, tonic::Status>>,
    ) -> Result<T> {
        let start = Instant::now();
        let result = call.await;
        let ms = start.elapsed().as_secs_f64() * 1e3;
        self.record(name, ms);
        result.map_err(|status| {
            self.fail(name, status.to_string());
            anyhow::anyhow!("{name}: {status}")
        })
    }

    fn record(&self, name: &'static str, ms: f64) {
        if let Ok(mut l) = self.latencies.lock() {
            l.entry(name).or_default().push(ms);
        }
    }

    fn fail(&self, name: &'static str, why: String) {
        if let Ok(mut f) = self.failures.lock() {
            f.entry(name).or_default().push(why);
        }
    }

    fn failed(&self) -> usize {
        self.failures
            .lock()
            .map_or(0, |f| f.values().map(Vec::len).sum())
    }

    fn print(&self) {
        let latencies = self.latencies.lock().map(|l| l.clone()).unwrap_or_default();
        let failures = self.failures.lock().map(|f| f.clone()).unwrap_or_default();
        println!("| call | calls | failed | p50 ms | p99 ms | max ms |");
        println!("|---|---:|---:|---:|---:|---:|");
        for (name, mut ms) in latencies {
            ms.sort_by(f64::total_cmp);
            let at = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
            println!(
                "| {name} | {} | {} | {:.1} | {:.1} | {:.1} |",
                ms.len(),
                failures.get(name).map_or(0, Vec::len),
                at(0.5),
                at(0.99),
                at(1.0)
            );
        }
        for (name, why) in failures {
            println!("failures of {name}: {:?}", &why[..why.len().min(3)]);
        }
    }
}

fn args() -> Result<(usize, usize, usize)> {
    Ok((
        numeric_flag("--robots", 200)?,
        numeric_flag("--tasks", 2)?,
        numeric_flag("--idle", 10_000)?,
    ))
}

/// A 1 MiB safetensors file (one U8 tensor), its bytes differing per `seed`.
fn artifact(seed: u64) -> Vec<u8> {
    let header = format!(
        r#"{{"w":{{"dtype":"U8","shape":[{n}],"data_offsets":[0,{n}]}}}}"#,
        n = MIB - 8 - 128
    );
    let header = format!("{header:<128}");
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    while bytes.len() < MIB {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        bytes.push((x >> 24) as u8);
    }
    bytes
}

/// The labelling tasks' GENERATED_IMAGE_SET: `FRAMES` 16 × 32 RGB frames.
fn image_set() -> Result<Vec<u8>> {
    let (h, w) = (16u32, 32u32);
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Image],
        height: h,
        width: w,
        frames: (0..FRAMES).map(|i| format!("frame{i:04}")).collect(),
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index)?;
    for f in 0..FRAMES {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([x as u8 * 8, y as u8 * 16, f as u8])
        });
        let mut png = std::io::Cursor::new(Vec::new());
        image::DynamicImage::ImageRgb8(img).write_to(&mut png, image::ImageFormat::Png)?;
        writer.push_frame(&[&png.into_inner()])?;
    }
    Ok(writer.finish()?)
}

/// Registers and joins `round_id`: the robot's connection and id.
async fn enroll(
    url: &str,
    name: String,
    round_id: u64,
    stats: &Stats,
) -> Result<(Connection, u64)> {
    let anonymous = Connection::connect(url, None).await?;
    let reg = stats
        .call(
            "Register",
            anonymous.robot().register(pb::RegisterRequest {
                enrollment_key: KEY.into(),
                name,
            }),
        )
        .await?
        .into_inner();
    let conn = anonymous.with_token(&reg.token)?;
    stats
        .call(
            "JoinRound",
            conn.robot().join_round(pb::JoinRoundRequest { round_id }),
        )
        .await?;
    Ok((conn, reg.client_id))
}

/// When the operator asked for each work item, to time its delivery (an
/// item delivered before its entry is here is not timed).
type Queued = Arc<Mutex<BTreeMap<u64, Instant>>>;

/// One busy robot after enrolling: subscribes, uploads its artifact (then
/// reports on `uploaded`), and answers `tasks` LABEL items that arrive on
/// its subscription.
async fn busy_robot(
    conn: Connection,
    round_id: u64,
    seed: u64,
    tasks: usize,
    stats: Arc<Stats>,
    queued: Queued,
    uploaded: tokio::sync::mpsc::Sender<()>,
) -> Result<()> {
    let mut items = stats
        .call(
            "Subscribe (open)",
            conn.robot().subscribe(pb::SubscribeRequest { round_id }),
        )
        .await?
        .into_inner();
    let bytes = artifact(seed);
    stats
        .call(
            "UploadArtifact (1 MiB)",
            conn.robot()
                .upload_artifact(futures::stream::iter(upload_messages(
                    ArtifactKind::EncoderUpdate,
                    0,
                    &bytes,
                    parl_proto::MAX_CHUNK_BYTES,
                ))),
        )
        .await?;
    uploaded.send(()).await.context("bench gone")?;
    let mut answered = 0;
    while answered < tasks {
        let item = match items.next().await {
            Some(Ok(item)) => item,
            Some(Err(status)) => {
                stats.fail("Subscribe (stream)", status.to_string());
                bail!("subscription: {status}");
            }
            None => {
                stats.fail("Subscribe (stream)", "ended".into());
                bail!("subscription ended");
            }
        };
        if let Some(at) = queued.lock().ok().and_then(|q| q.get(&item.id).copied()) {
            stats.record(
                "Subscribe (item delivered)",
                at.elapsed().as_secs_f64() * 1e3,
            );
        }
        if item.kind != WorkKind::Label as i32 {
            continue;
        }
        let set = item.inputs.first().context("LABEL item without input")?;
        let mut robot = conn.robot();
        stats
            .call("DownloadArtifact (image set)", async {
                let mut stream = robot
                    .download_artifact(pb::DownloadRequest {
                        sha256: set.clone(),
                        offset: 0,
                    })
                    .await?
                    .into_inner();
                while let Some(message) = stream.next().await {
                    message?;
                }
                Ok(())
            })
            .await?;
        let labels = (0..FRAMES)
            .map(|f| pb::Label {
                frame_index: f,
                torque: 0.5 + 0.01 * f as f32,
            })
            .collect();
        stats
            .call(
                "SubmitLabels",
                conn.robot().submit_labels(pb::SubmitLabelsRequest {
                    work_id: item.id,
                    labels,
                }),
            )
            .await?;
        answered += 1;
    }
    Ok(())
}

/// Moves a round from OPEN to LABELLING (no cloud steps: the operator
/// drives the stages).
async fn open_labelling(admin: &Connection, round_id: u64) -> Result<()> {
    for to in [
        RoundStage::GeneratorTraining,
        RoundStage::Uploads,
        RoundStage::Augmenting,
        RoundStage::Labelling,
    ] {
        admin
            .operator()
            .advance_round(pb::AdvanceRoundRequest {
                round_id,
                to: to as i32,
                reason: "load bench".into(),
            })
            .await?;
    }
    Ok(())
}

async fn start_round(admin: &Connection, min_robots: usize) -> Result<u64> {
    Ok(admin
        .operator()
        .start_round(pb::StartRoundRequest {
            config: Some(pb::RoundConfig {
                min_robots: min_robots as u32,
                image_height: 16,
                image_width: 32,
                lease_seconds: 600,
                ..Default::default()
            }),
        })
        .await?
        .into_inner()
        .id)
}

struct Busy {
    wall_s: f64,
    upload_s: f64,
    label_s: f64,
    cpu_s: f64,
    peak_rss_mib: f64,
}

async fn busy_fleet(
    server: &Server,
    robots: usize,
    tasks: usize,
    stats: &Arc<Stats>,
) -> Result<Busy> {
    let admin = Connection::connect(&server.url, Some(ADMIN)).await?;
    let round_id = start_round(&admin, robots).await?;
    server.reset_peak();
    let cpu_start = server.cpu_ticks()?;
    let start = Instant::now();
    let enrolled = futures::future::join_all((0..robots).map(|i| {
        let (url, stats) = (server.url.clone(), Arc::clone(stats));
        tokio::spawn(async move { enroll(&url, format!("busy-{i}"), round_id, &stats).await })
    }))
    .await;
    let mut fleet = Vec::new();
    for e in enrolled {
        fleet.push(e??);
    }
    open_labelling(&admin, round_id).await?;
    let set = image_set()?;
    let set_sha = stats
        .call(
            "UploadArtifact (operator, image set)",
            admin
                .operator()
                .upload_artifact(futures::stream::iter(upload_messages(
                    ArtifactKind::GeneratedImageSet,
                    round_id,
                    &set,
                    parl_proto::MAX_CHUNK_BYTES,
                ))),
        )
        .await?
        .into_inner()
        .artifact
        .context("no artifact")?
        .sha256;

    let queued: Queued = Arc::default();
    let (uploaded_tx, mut uploaded) = tokio::sync::mpsc::channel(robots);
    let upload_start = Instant::now();
    let mut handles = Vec::new();
    for (i, (conn, _)) in fleet.iter().enumerate() {
        handles.push(tokio::spawn(busy_robot(
            conn.clone(),
            round_id,
            i as u64 + 1,
            tasks,
            Arc::clone(stats),
            Arc::clone(&queued),
            uploaded_tx.clone(),
        )));
    }
    drop(uploaded_tx);
    for _ in 0..robots {
        uploaded
            .recv()
            .await
            .context("a robot failed before uploading")?;
    }
    let upload_s = upload_start.elapsed().as_secs_f64();

    let label_start = Instant::now();
    for _ in 0..tasks {
        for (_, id) in &fleet {
            let asked = Instant::now();
            let item = stats
                .call(
                    "CreateWorkItem (operator)",
                    admin
                        .operator()
                        .create_work_item(pb::CreateWorkItemRequest {
                            round_id,
                            kind: WorkKind::Label as i32,
                            client_id: *id,
                            inputs: vec![set_sha.clone()],
                            params_json: format!(r#"{{"frames": {FRAMES}}}"#),
                            sub_round: 0,
                        }),
                )
                .await?
                .into_inner();
            if let Ok(mut q) = queued.lock() {
                q.insert(item.id, asked);
            }
        }
    }
    for handle in handles {
        handle.await??;
    }
    let label_s = label_start.elapsed().as_secs_f64();
    let wall_s = start.elapsed().as_secs_f64();
    let cpu_s = (server.cpu_ticks()? - cpu_start) as f64 / clock_ticks();
    let (_, peak_kib) = server.memory()?;
    Ok(Busy {
        wall_s,
        upload_s,
        label_s,
        cpu_s,
        peak_rss_mib: peak_kib as f64 / 1024.0,
    })
}

fn clock_ticks() -> f64 {
    // SAFETY: sysconf only reads a system constant.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if ticks > 0 { ticks as f64 } else { 100.0 }
}

struct Idle {
    rss_before_mib: f64,
    rss_after_mib: f64,
    per_robot_kib: f64,
    enroll_s: f64,
    idle_cpu_s: f64,
}

/// Idle subscribed robots: the streams stay open (held here) while the
/// server's memory is read.
async fn idle_fleet(server: &Server, robots: usize, stats: &Arc<Stats>) -> Result<Idle> {
    let admin = Connection::connect(&server.url, Some(ADMIN)).await?;
    let round_id = start_round(&admin, 1).await?;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let (rss_before, _) = server.memory()?;
    let start = Instant::now();
    // Enrolled 100 at a time: the point is the server's steady state, not
    // a registration storm (phase 1 measured that).
    let gate = Arc::new(Semaphore::new(100));
    let subscribed = futures::future::join_all((0..robots).map(|i| {
        let (url, stats, gate) = (server.url.clone(), Arc::clone(stats), Arc::clone(&gate));
        tokio::spawn(async move {
            let _permit = gate.acquire_owned().await?;
            let (conn, _) = enroll(&url, format!("idle-{i}"), round_id, &stats).await?;
            let stream = stats
                .call(
                    "Subscribe (open, idle)",
                    conn.robot().subscribe(pb::SubscribeRequest { round_id }),
                )
                .await?
                .into_inner();
            anyhow::Ok((conn, stream))
        })
    }))
    .await;
    let mut held = Vec::new();
    for s in subscribed {
        held.push(s??);
    }
    let enroll_s = start.elapsed().as_secs_f64();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let cpu_start = server.cpu_ticks()?;
    tokio::time::sleep(Duration::from_secs(10)).await;
    let idle_cpu_s = (server.cpu_ticks()? - cpu_start) as f64 / clock_ticks();
    let (rss_after, _) = server.memory()?;
    // Every stream still open: none ended or failed while idle.
    for (_, stream) in &mut held {
        if let Ok(Some(message)) =
            tokio::time::timeout(Duration::from_millis(1), stream.next()).await
        {
            stats.fail("Subscribe (stream, idle)", format!("{message:?}"));
        }
    }
    drop(held);
    Ok(Idle {
        rss_before_mib: rss_before as f64 / 1024.0,
        rss_after_mib: rss_after as f64 / 1024.0,
        per_robot_kib: rss_after.saturating_sub(rss_before) as f64 / robots as f64,
        enroll_s,
        idle_cpu_s,
    })
}

/// Lifts this process's soft open-file limit to its hard limit: one socket
/// a simulated robot, plus room for the runtime. The server child inherits it.
fn raise_open_file_limit(robots: usize) -> Result<()> {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit/setrlimit write/read only the struct passed.
    if unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut limit) } != 0 {
        bail!("getrlimit: {}", std::io::Error::last_os_error());
    }
    limit.rlim_cur = limit.rlim_max;
    if unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &limit) } != 0 {
        bail!("setrlimit: {}", std::io::Error::last_os_error());
    }
    let needed = robots as u64 + 256;
    if limit.rlim_cur < needed {
        bail!(
            "{robots} robots need {needed} open files; the hard limit is {} (ulimit -Hn)",
            limit.rlim_cur
        );
    }
    Ok(())
}

#[tokio::main]
async fn main() -> Result<()> {
    let (robots, tasks, idle_robots) = args()?;
    let dir = tempfile::tempdir()?;
    let config = dir.path().join("server.toml");
    // The operator drives the stages: no cloud steps between them. Every
    // simulated robot comes from 127.0.0.1, so the per-peer Register limit is
    // lifted, and the connection cap raised above the fleet (one connection a
    // robot).
    let max_connections = robots + idle_robots + 64;
    std::fs::write(
        &config,
        format!(
            "cloud_steps = false\n[limits]\nregister_per_minute = 0\nmax_connections = {max_connections}\n"
        ),
    )?;
    raise_open_file_limit(robots + idle_robots)?;
    let config = config.to_str().context("config path")?.to_owned();
    let server = Server::start_with(&dir.path().join("load.db"), &["--config", &config])?;
    let stats = Arc::new(Stats::default());
    let started = Instant::now();
    let (busy, idle) = tokio::time::timeout(TIME_LIMIT, async {
        let busy = busy_fleet(&server, robots, tasks, &stats).await?;
        let idle = idle_fleet(&server, idle_robots, &stats).await?;
        anyhow::Ok((busy, idle))
    })
    .await
    .context("the bench ran past its time limit")??;

    println!(
        "load bench: {robots} busy robots × {tasks} labelling tasks, {idle_robots} idle subscribed robots, {:.1} s in all",
        started.elapsed().as_secs_f64()
    );
    stats.print();
    let uploaded_mib = robots as f64;
    println!();
    println!("| measure | value |");
    println!("|---|---:|");
    println!("| busy phase wall time | {:.1} s |", busy.wall_s);
    println!(
        "| subscribe + 1 MiB upload, all robots | {:.2} s ({:.0} MiB/s, {:.0} uploads/s) |",
        busy.upload_s,
        uploaded_mib / busy.upload_s,
        robots as f64 / busy.upload_s
    );
    println!(
        "| labelling, all tasks | {:.2} s ({:.0} tasks/s, {:.0} labels/s) |",
        busy.label_s,
        (robots * tasks) as f64 / busy.label_s,
        (robots * tasks) as f64 * f64::from(FRAMES) / busy.label_s
    );
    println!("| server CPU time, busy phase | {:.1} s |", busy.cpu_s);
    println!(
        "| server peak RSS, busy phase | {:.1} MiB |",
        busy.peak_rss_mib
    );
    println!(
        "| idle: server RSS before → after {idle_robots} subscribed robots | {:.1} → {:.1} MiB |",
        idle.rss_before_mib, idle.rss_after_mib
    );
    println!(
        "| idle: server RSS per subscribed robot | {:.1} KiB |",
        idle.per_robot_kib
    );
    println!(
        "| idle: server CPU over 10 s with every robot subscribed | {:.2} s ({:.1} % of one core) |",
        idle.idle_cpu_s,
        idle.idle_cpu_s * 10.0
    );
    println!(
        "| idle: enrolling and subscribing them | {:.1} s |",
        idle.enroll_s
    );
    let failed = stats.failed();
    println!("| failed calls | {failed} |");
    if failed > 0 {
        bail!("{failed} calls failed");
    }
    Ok(())
}

//! Full rounds end to end with real robots (`parl-client`'s work loop, local
//! IL, generator training, labelling, fine-tuning) and a real server with its
//! cloud coordinator, over gRPC on loopback, at 16×32 with the tiny preset:
//!
//! * a robot that answers every labelling task with random torques, among
//!   three labellers, moves no aggregated label by more than the bound;
//! * the server binary SIGKILLed mid-round and restarted on the same
//!   database and port completes the round, each cloud artifact made once,
//!   no label stored twice;
//! * a robot whose data is AirSim drives plus Cityscapes-layout annotated
//!   frames (the formats `parl-client run --format` reads) completes a
//!   round beside two robots with data in ours;
//! * a Python robot (`clients/python`, NumPy policy, no generator) completes
//!   a round beside two Rust robots (needs `PARL_PYTHON`).

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{ADMIN_TOKEN, ok, register_robot, spawn_server};
use parl_client::Connection;
use parl_client::pipeline::data::{DataFormat, DataSource, RobotData};
use parl_client::pipeline::evaluation::offline;
use parl_client::pipeline::supervise::{RetryPolicy, run_robot_supervised};
use parl_client::pipeline::training::TrainingConfig;
use parl_client::pipeline::{Labeller, PipelineConfig, RobotOutcome};
use parl_dat::checkpoint::{validate_safetensors, var_builder_from};
use parl_dat::policy::PilotNet;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use parl_server::round::aggregate::{Answer, LabelSet, MapToLabel, aggregate_map};
use parl_server::round::quality::QualityScores;
use parl_sim::dataset::{Dataset, ours};
use parl_sim::frames::{RecordingConfig, balanced_eval_set, record};
use parl_test_support::foreign_datasets::write_drives_and_annotations;
use parl_test_support::{assert_closed, collect_download};

const ENVIRONMENTS: [&str; 3] = ["suburb", "downtown", "mountain"];
const BOUND: f32 = 0.3;

/// Records a small world for robot `i` under `root`; its data directory.
fn world(root: &Path, i: usize) -> PathBuf {
    let env = parl_sim::environments::by_name(ENVIRONMENTS[i]).expect("environment");
    let dir = root.join(ENVIRONMENTS[i]);
    let cfg = RecordingConfig {
        height: 16,
        width: 32,
        ..RecordingConfig::default()
    };
    let seed = 100 + i as u64;
    ours::write(
        &dir.join("train"),
        &Dataset::from_frames(record(&env, seed, 48, cfg)),
    )
    .expect("train data");
    ours::write(
        &dir.join("heldout"),
        &Dataset::from_frames(balanced_eval_set(&env, seed + 7, 4, 16, 32)),
    )
    .expect("held-out data");
    dir
}

fn round_config() -> pb::RoundConfig {
    pb::RoundConfig {
        min_robots: 3,
        image_height: 16,
        image_width: 32,
        model_preset: "tiny".into(),
        generator_sub_rounds: 1,
        augment_maps_per_robot: 8,
        filter_threshold: 0.01,
        aggregation_bound: BOUND,
        assisted_policy_epochs: 1,
        fine_tune_epochs: 1,
        lease_seconds: 5,
        ..Default::default()
    }
}

fn pipeline(round_id: u64, work_dir: PathBuf, seed: u64, labeller: Labeller) -> PipelineConfig {
    PipelineConfig {
        training: TrainingConfig {
            epochs: 2,
            batch_size: 8,
            learning_rate: 1e-3,
            seed,
            progress: false,
            ..TrainingConfig::default()
        },
        closed_loop_episodes: 0,
        labeller,
        ..PipelineConfig::new(round_id, work_dir)
    }
}

async fn get_round(admin: &Connection, round_id: u64) -> pb::Round {
    ok(
        admin.operator().get_round(pb::GetRoundRequest { round_id }),
        "get round",
    )
    .await
}

/// Waits (at most `limit`) until the round is in `stage` or has ended.
async fn wait_for(
    admin: &Connection,
    round_id: u64,
    stage: RoundStage,
    limit: Duration,
) -> pb::Round {
    let started = Instant::now();
    loop {
        if let Ok(r) = admin
            .operator()
            .get_round(pb::GetRoundRequest { round_id })
            .await
        {
            let r = r.into_inner();
            if r.stage >= stage as i32 {
                return r;
            }
        }
        assert!(
            started.elapsed() < limit,
            "round {round_id} did not reach {stage:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Records robot `i`'s world as a user with AirSim drives and a few
/// annotated frames would have it: 48 steered frames as an AirSim
/// recording (no maps), 12 frames of the same world with maps in the
/// Cityscapes layout (no steering); its data sources.
fn airsim_and_cityscapes(root: &Path, i: usize) -> Vec<DataSource> {
    let (drives, annotated) = (root.join("drives"), root.join("annotated"));
    let run = drives.join("run-1");
    write_drives_and_annotations(&run, &annotated, ENVIRONMENTS[i], 100 + i as u64, 48);
    vec![
        DataSource {
            dir: drives,
            format: DataFormat::Airsim,
        },
        DataSource {
            dir: annotated,
            format: DataFormat::Cityscapes,
        },
    ]
}

/// Starts a round, three robots on it (robot `i` labels with `labellers[i]`,
/// its data in ours), waits until they joined and opens generator training.
async fn start_robots(
    url: &str,
    root: &Path,
    labellers: [Labeller; 3],
) -> (u64, Vec<tokio::task::JoinHandle<RobotOutcome>>) {
    let sources = (0..3)
        .map(|i| vec![DataSource::ours(world(root, i))])
        .collect();
    start_robots_on(url, root, labellers, sources).await
}

/// [`start_robots`] with robot `i`'s data read from `sources[i]`.
async fn start_robots_on(
    url: &str,
    root: &Path,
    labellers: [Labeller; 3],
    sources: Vec<Vec<DataSource>>,
) -> (u64, Vec<tokio::task::JoinHandle<RobotOutcome>>) {
    let (admin, round_id) = start_round(url).await;
    let mut handles = Vec::new();
    for (i, (labeller, sources)) in labellers.into_iter().zip(sources).enumerate() {
        handles.push(spawn_robot(url, root, round_id, i, labeller, sources).await);
    }
    open_generator_training(&admin, round_id, 3).await;
    (round_id, handles)
}

/// A new round with [`round_config`], and the operator's connection.
async fn start_round(url: &str) -> (Connection, u64) {
    let admin = Connection::connect(url, Some(ADMIN_TOKEN))
        .await
        .expect("admin");
    let round_id = admin
        .operator()
        .start_round(pb::StartRoundRequest {
            config: Some(round_config()),
        })
        .await
        .expect("start round")
        .into_inner()
        .id;
    (admin, round_id)
}

/// Registers Rust robot `i` (named after its environment) and runs its
/// whole round in a task.
async fn spawn_robot(
    url: &str,
    root: &Path,
    round_id: u64,
    i: usize,
    labeller: Labeller,
    sources: Vec<DataSource>,
) -> tokio::task::JoinHandle<RobotOutcome> {
    let (_, _, conn) = register_robot(url, ENVIRONMENTS[i]).await;
    let cfg = pipeline(
        round_id,
        root.join("work").join(ENVIRONMENTS[i]),
        i as u64,
        labeller,
    );
    tokio::spawn(async move {
        run_robot_supervised(
            &conn,
            ENVIRONMENTS[i],
            || Ok(RobotData::load_sources(&sources, Some((16, 32)))?),
            &cfg,
            RetryPolicy::default(),
        )
        .await
        .expect("robot")
    })
}

/// Waits until `participants` robots joined and opens generator training.
async fn open_generator_training(admin: &Connection, round_id: u64, participants: usize) {
    let started = Instant::now();
    while get_round(admin, round_id).await.participants.len() < participants {
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "robots did not join"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    admin
        .operator()
        .advance_round(pb::AdvanceRoundRequest {
            round_id,
            to: RoundStage::GeneratorTraining as i32,
            reason: "all robots joined".into(),
        })
        .await
        .expect("open generator training");
}

async fn cloud_artifact(admin: &Connection, round_id: u64, kind: ArtifactKind) -> Vec<Vec<u8>> {
    let listed = admin
        .operator_artifacts(round_id, kind)
        .await
        .expect("list");
    let mut out = Vec::new();
    for a in listed.iter().filter(|a| a.owner_client_id == 0) {
        let request = pb::DownloadRequest {
            sha256: a.sha256.clone(),
            offset: 0,
        };
        let stream = ok(admin.operator().download_artifact(request), "download").await;
        out.push(collect_download(stream).await.expect("chunk").1);
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_random_labeller_among_three_moves_no_label_beyond_the_bound() {
    let server = common::TestServer::start().await;
    let root = tempfile::tempdir().expect("tempdir");
    let labellers = [
        Labeller::LocalPolicy,
        Labeller::Random { seed: 9 },
        Labeller::LocalPolicy,
    ];
    let (round_id, tasks) = start_robots(&server.url, root.path(), labellers).await;
    let mut outcomes = Vec::new();
    for t in tasks {
        outcomes.push(t.await.expect("robot task"));
    }
    let admin = server.connect(Some(ADMIN_TOKEN)).await;
    let round = get_round(&admin, round_id).await;
    assert_closed(&round);
    let random_robot = outcomes[1].client_id as i64;

    let sets = cloud_artifact(&admin, round_id, ArtifactKind::LabelSet).await;
    assert_eq!(sets.len(), 1, "one LABEL_SET");
    let set: LabelSet = serde_json::from_slice(&sets[0]).expect("label set JSON");
    assert!(!set.maps.is_empty());
    let mut compared = 0;
    for map in &set.maps {
        assert!(
            map.votes.iter().any(|v| v.robot == random_robot),
            "map {}: the random robot labelled every map",
            map.map
        );
        let Some(label) = map.label else { continue };
        // Experience weighting trusts the robot that drove a situation: on a
        // map where the random robot holds half the weight or more (its
        // environment's own situation, which the others never met) it sets
        // the label, and nothing can tell it from an honest expert
        // (docs/round.md, "POLICY_TRAINING"). The bound holds everywhere else.
        let total: u64 = map.votes.iter().map(|v| v.weight).sum();
        let random_weight: u64 = map
            .votes
            .iter()
            .filter(|v| v.robot == random_robot)
            .map(|v| v.weight)
            .sum();
        if 2 * random_weight >= total {
            continue;
        }
        // The same farm's verdict without the random robot's vote.
        let honest: Vec<Answer> = map
            .votes
            .iter()
            .filter(|v| v.robot != random_robot)
            .flat_map(|v| {
                v.answers.iter().map(move |a| Answer {
                    map: map.map,
                    robot: v.robot,
                    work_item: a.work_item,
                    style_robot: a.style_robot,
                    frame_index: a.frame_index,
                    torque: a.torque,
                })
            })
            .collect();
        let refs: Vec<&Answer> = honest.iter().collect();
        // The same weights the farm gave each robot's vote on this map.
        let weight = |robot| {
            map.votes
                .iter()
                .find(|v| v.robot == robot)
                .map_or(1, |v| v.weight)
        };
        let target = MapToLabel {
            frame: map.frame.clone(),
            task: map.task.clone(),
        };
        if let Some(honest_label) = aggregate_map(map.map, &target, &refs, BOUND, 2, &weight).label
        {
            assert!(
                (label - honest_label).abs() <= BOUND,
                "map {}: label {label} vs {honest_label} without the random labeller",
                map.map
            );
            compared += 1;
        }
    }
    assert!(
        compared > 0,
        "no map kept a label with and without the random labeller"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_with_airsim_drives_and_cityscapes_annotations_completes_a_round() {
    let server = common::TestServer::start().await;
    let root = tempfile::tempdir().expect("tempdir");
    let sources = vec![
        vec![DataSource::ours(world(root.path(), 0))],
        airsim_and_cityscapes(&root.path().join("foreign"), 1),
        vec![DataSource::ours(world(root.path(), 2))],
    ];
    let (round_id, tasks) = start_robots_on(
        &server.url,
        root.path(),
        [Labeller::LocalPolicy; 3],
        sources,
    )
    .await;
    let mut outcomes = Vec::new();
    for t in tasks {
        outcomes.push(t.await.expect("robot task"));
    }
    let admin = server.connect(Some(ADMIN_TOKEN)).await;
    assert_closed(&get_round(&admin, round_id).await);
    let foreign = &outcomes[1];
    // The AirSim drives: the last fifth held out, the rest imitated.
    assert_eq!((foreign.train_frames, foreign.heldout_frames), (38, 10));
    // The segmenter learnt from the 12 annotated frames and predicted maps
    // for the 38 drives; the bundle holds both.
    let segmentation = foreign.segmentation.as_ref().expect("drives segmented");
    assert_eq!((segmentation.trained_on, segmentation.segmented), (12, 38));
    assert_eq!(foreign.bundle_frames, 38 + 12);
    assert!(foreign.offline.overall.mae.is_finite());
    assert!(!foreign.labels.is_empty(), "it labelled for the others");
    server.stop().await;
}

/// The JSON report `parl_client.numpy_robot` prints last.
#[derive(Debug, serde::Deserialize)]
struct PythonRobotReport {
    robot: i64,
    labels: u64,
    items: std::collections::BTreeMap<String, u32>,
    assisted_mae: f64,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_python_robot_completes_a_round_beside_two_rust_robots() {
    let test = "a_python_robot_completes_a_round_beside_two_rust_robots";
    let Some(python) = parl_test_support::python::interpreter(test) else {
        return;
    };
    let server = common::TestServer::start().await;
    let root = tempfile::tempdir().expect("tempdir");
    let (admin, round_id) = start_round(&server.url).await;
    let mut rust = Vec::new();
    for i in 0..2 {
        let sources = vec![DataSource::ours(world(root.path(), i))];
        rust.push(
            spawn_robot(
                &server.url,
                root.path(),
                round_id,
                i,
                Labeller::LocalPolicy,
                sources,
            )
            .await,
        );
    }
    // Mountain's robot is the NumPy one: it trains no generator, so its maps
    // are painted in the two Rust robots' styles only.
    let data = world(root.path(), 2);
    let python_robot = tokio::process::Command::new(&python)
        .args(["-m", "parl_client.numpy_robot", "--server", &server.url])
        .args([
            "--enrollment-key",
            common::ENROLLMENT_KEY,
            "--name",
            "mountain-numpy",
        ])
        .args(["--round", &round_id.to_string()])
        .arg("--data")
        .arg(data.join("train"))
        .arg("--heldout")
        .arg(data.join("heldout"))
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .stdout(std::process::Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .expect("start the Python robot");
    open_generator_training(&admin, round_id, 3).await;
    for task in rust {
        task.await.expect("robot task");
    }
    let output = tokio::time::timeout(Duration::from_secs(120), python_robot.wait_with_output())
        .await
        .expect("the Python robot ends with the round")
        .expect("Python robot output");
    assert!(output.status.success(), "Python robot: {}", output.status);
    let round = get_round(&admin, round_id).await;
    assert_closed(&round);
    let stdout = String::from_utf8_lossy(&output.stdout);
    let report: PythonRobotReport =
        serde_json::from_str(stdout.lines().last().expect("a report line")).expect("report JSON");
    for kind in [
        "WORK_KIND_TRAIN_GENERATOR",
        "WORK_KIND_UPLOAD_ARTIFACTS",
        "WORK_KIND_FINE_TUNE",
    ] {
        assert_eq!(
            report.items.get(kind),
            Some(&1),
            "{kind} done once: {report:?}"
        );
    }
    assert!(report.labels > 0, "it labelled painted frames: {report:?}");

    // Its maps were augmented and its votes counted; no style is its own.
    let sets = cloud_artifact(&admin, round_id, ArtifactKind::LabelSet).await;
    let set: LabelSet = serde_json::from_slice(&sets[0]).expect("label set JSON");
    assert!(
        set.maps
            .iter()
            .any(|m| m.votes.iter().any(|v| v.robot == report.robot)),
        "its labels reached the label set"
    );
    let maps = cloud_artifact(&admin, round_id, ArtifactKind::AugmentedMapSet).await;
    let mut splitter = parl_proto::bundle::BundleSplitter::new();
    splitter.feed(&maps[0]).expect("augmented map set");
    let index = splitter.finish().expect("bundle index");
    assert!(
        index.source.iter().any(|s| s.robot == report.robot as u64),
        "its maps were augmented"
    );
    let scores = cloud_artifact(&admin, round_id, ArtifactKind::QualityScores).await;
    let scores: QualityScores = serde_json::from_slice(&scores[0]).expect("QUALITY_SCORES");
    let styles: Vec<i64> = scores.styles.iter().map(|s| s.style_robot).collect();
    assert_eq!(styles.len(), 2);
    assert!(!styles.contains(&report.robot));

    // Its NumPy inference of the assisted policy is the Rust network's.
    let policy = cloud_artifact(&admin, round_id, ArtifactKind::AssistedPolicy).await;
    let cfg = parl_dat::policy::PolicyConfig::tiny();
    let specs = PilotNet::tensor_specs(&cfg).expect("specs");
    let params = validate_safetensors(&specs, &policy[0]).expect("assisted policy");
    let vb = var_builder_from(&params, &specs, &candle_core::Device::Cpu).expect("weights");
    let net = PilotNet::new(&cfg, vb).expect("policy");
    let heldout = ours::read(&data.join("heldout")).expect("held-out data");
    let rust_mae = offline(&net, &cfg, &heldout.samples, 0.1)
        .expect("evaluation")
        .overall
        .mae;
    assert!(
        (f64::from(rust_mae) - report.assisted_mae).abs() < 1e-4,
        "assisted policy MAE: Rust {rust_mae}, NumPy {}",
        report.assisted_mae
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_killed_mid_round_and_restarted_completes_it() {
    let root = tempfile::tempdir().expect("tempdir");
    let db = root.path().join("parl.db");
    let (mut child, url) = spawn_server(&db, "127.0.0.1:0");
    let listen = url.trim_start_matches("http://").to_owned();
    let (round_id, tasks) = start_robots(&url, root.path(), [Labeller::LocalPolicy; 3]).await;

    let admin = Connection::connect(&url, Some(ADMIN_TOKEN))
        .await
        .expect("admin");
    let reached = wait_for(
        &admin,
        round_id,
        RoundStage::Augmenting,
        Duration::from_secs(300),
    )
    .await;
    assert!(
        reached.stage < RoundStage::Closed as i32,
        "round ended before the kill"
    );
    child.kill().expect("SIGKILL");
    child.wait().expect("reap");

    let (mut child, url_again) = spawn_server(&db, &listen);
    assert_eq!(url_again, url, "restarted on the same port");
    let mut outcomes = Vec::new();
    for t in tasks {
        outcomes.push(t.await.expect("robot task"));
    }
    let round = get_round(&admin, round_id).await;
    assert_closed(&round);
    for o in &outcomes {
        assert!(
            o.parl.is_some(),
            "{} fine-tuned the assisted policy",
            o.name
        );
    }
    for kind in [
        ArtifactKind::AugmentedMapSet,
        ArtifactKind::QualityScores,
        ArtifactKind::LabelSet,
        ArtifactKind::AssistedPolicy,
    ] {
        assert_eq!(
            cloud_artifact(&admin, round_id, kind).await.len(),
            1,
            "{} made once",
            kind.as_str_name()
        );
    }
    let pool = sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display()))
        .await
        .expect("db");
    let (labels, distinct): (i64, i64) = sqlx::query_as(
        "SELECT COUNT(*), COUNT(DISTINCT work_id || ':' || frame_index) FROM labels WHERE round_id = ?",
    )
    .bind(round_id as i64)
    .fetch_one(&pool)
    .await
    .expect("labels");
    assert!(labels > 0);
    assert_eq!(labels, distinct, "no frame of a task labelled twice");
    pool.close().await;
    child.kill().expect("stop server");
    child.wait().expect("reap");
}

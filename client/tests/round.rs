//! The robot's work loop against a real `parl-server` on 127.0.0.1:0, with
//! the test playing the cloud through the Admin service: it moves the round,
//! queues work items and uploads the cloud's artifacts (a seeded shared
//! encoder, a generated image set, an assisted policy) made with `parl-dat`.
//! 16×32 frames and the tiny preset keep every step to seconds.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::time::Duration;

use futures::StreamExt;
use parl_client::Connection;
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::progress::{HeldItem, Progress};
use parl_client::pipeline::training::TrainingConfig;
use parl_client::pipeline::{PipelineConfig, RobotOutcome, run_robot};
use parl_client::transfer::admin_upload_file;
use parl_dat::checkpoint::{parameters_of, to_safetensors_bytes, validate_safetensors};
use parl_dat::optim::AdamConfig;
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::{Config as ModelConfig, ParameterSetKind};
use parl_proto::bundle::{BundleIndex, BundleWriter, Layer, VERSION};
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, WorkKind, WorkState};
use parl_sim::dataset::Sample;
use parl_sim::frames::{RecordingConfig, record};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

const ENROLLMENT_KEY: &str = "round-test-enrollment";
const ADMIN_TOKEN: &str = "round-test-admin";
const H: usize = 16;
const W: usize = 32;

struct Server {
    url: String,
    db: PathBuf,
    _dir: tempfile::TempDir,
    stop: oneshot::Sender<()>,
    task: JoinHandle<Result<(), parl_server::ServeError>>,
}

impl Server {
    async fn start() -> anyhow::Result<Self> {
        let dir = tempfile::tempdir()?;
        let db = dir.path().join("parl.db");
        let config = parl_server::Config {
            db: db.clone(),
            enrollment_key: ENROLLMENT_KEY.into(),
            admin_token: ADMIN_TOKEN.into(),
            read_connections: 2,
            // The test plays the cloud through the Admin service.
            cloud_steps: false,
            ..parl_server::Config::default()
        };
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let url = format!("http://{}", listener.local_addr()?);
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(parl_server::serve_on(listener, config, async {
            let _ = stopped.await;
        }));
        Ok(Self {
            url,
            db,
            _dir: dir,
            stop,
            task,
        })
    }

    async fn admin(&self) -> anyhow::Result<Connection> {
        Ok(Connection::connect(&self.url, Some(ADMIN_TOKEN)).await?)
    }

    /// Registers a robot: (client id, connection).
    async fn robot(&self, name: &str) -> anyhow::Result<(u64, Connection)> {
        let anonymous = Connection::connect(&self.url, None).await?;
        let r = anonymous.register(ENROLLMENT_KEY, name).await?;
        Ok((r.client_id, anonymous.with_token(&r.token)?))
    }

    async fn stop(self) -> anyhow::Result<()> {
        let _ = self.stop.send(());
        self.task.await??;
        Ok(())
    }
}

/// World frames of one environment at 16×32; `unmapped` training frames
/// lose their maps (the robot must segment them).
fn robot_data(seed: u64, unmapped: usize) -> RobotData {
    let env = parl_sim::environments::by_name("suburb").expect("built-in environment");
    let cfg = RecordingConfig {
        height: H as u32,
        width: W as u32,
        ..RecordingConfig::default()
    };
    let mut train: Vec<Sample> = record(&env, seed, 14, cfg)
        .into_iter()
        .map(Sample::from)
        .collect();
    for s in train.iter_mut().take(unmapped) {
        s.semantic = None;
        s.instance = None;
    }
    let heldout = record(&env, seed + 100, 4, cfg)
        .into_iter()
        .map(Sample::from)
        .collect();
    RobotData {
        source: PathBuf::from("test"),
        train,
        maps_only: Vec::new(),
        heldout,
        validation: Vec::new(),
        world_environment: Some("suburb".into()),
    }
}

fn pipeline(round_id: u64, work_dir: &Path) -> PipelineConfig {
    PipelineConfig {
        training: TrainingConfig {
            epochs: 2,
            batch_size: 8,
            ..TrainingConfig::default()
        },
        generator_batch_size: 4,
        segmenter_epochs: 2,
        closed_loop_episodes: 1,
        ..PipelineConfig::new(round_id, work_dir.to_owned())
    }
}

fn model() -> ModelConfig {
    ModelConfig::preset("tiny")
        .expect("tiny preset")
        .at_resolution(H, W)
}

async fn start_round(admin: &Connection) -> anyhow::Result<u64> {
    let round = admin
        .operator()
        .start_round(pb::StartRoundRequest {
            config: Some(pb::RoundConfig {
                model_preset: "tiny".into(),
                image_height: H as u32,
                image_width: W as u32,
                min_robots: 1,
                generator_sub_rounds: 1,
                ..Default::default()
            }),
        })
        .await?
        .into_inner();
    Ok(round.id)
}

async fn advance(admin: &Connection, round_id: u64, to: RoundStage) -> anyhow::Result<()> {
    admin
        .operator()
        .advance_round(pb::AdvanceRoundRequest {
            round_id,
            to: to as i32,
            reason: "test plays the cloud".into(),
        })
        .await?;
    Ok(())
}

async fn items(admin: &Connection, round_id: u64) -> anyhow::Result<Vec<pb::WorkItem>> {
    Ok(admin.operator_work_items(round_id).await?)
}

type RobotTask = JoinHandle<Result<RobotOutcome, parl_client::pipeline::PipelineError>>;

/// Waits until item `id` is DONE or FAILED; returns it. Gives up when the
/// robot stopped (it would never settle then).
async fn settled(
    admin: &Connection,
    robot: &RobotTask,
    round_id: u64,
    id: u64,
) -> anyhow::Result<pb::WorkItem> {
    loop {
        // Read before listing: a robot that had stopped by then has done
        // everything it will do.
        let stopped = robot.is_finished();
        if let Some(item) = items(admin, round_id)
            .await?
            .into_iter()
            .find(|i| i.id == id)
            && (item.state == WorkState::Done as i32 || item.state == WorkState::Failed as i32)
        {
            return Ok(item);
        }
        anyhow::ensure!(!stopped, "the robot stopped before item {id} settled");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The single item of `kind` queued last.
async fn last_item(
    admin: &Connection,
    round_id: u64,
    kind: WorkKind,
) -> anyhow::Result<pb::WorkItem> {
    items(admin, round_id)
        .await?
        .into_iter()
        .rev()
        .find(|i| i.kind == kind as i32)
        .ok_or_else(|| anyhow::anyhow!("no {kind:?} item"))
}

async fn wait_joined(
    admin: &Connection,
    robot: &RobotTask,
    round_id: u64,
    client_id: u64,
) -> anyhow::Result<()> {
    loop {
        let stopped = robot.is_finished();
        let round = admin
            .operator()
            .get_round(pb::GetRoundRequest { round_id })
            .await?
            .into_inner();
        if round.participants.contains(&client_id) {
            return Ok(());
        }
        anyhow::ensure!(!stopped, "the robot stopped before joining");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn upload_cloud(
    admin: &Connection,
    dir: &Path,
    name: &str,
    bytes: &[u8],
    kind: ArtifactKind,
    round_id: u64,
) -> anyhow::Result<String> {
    let path = dir.join(name);
    std::fs::write(&path, bytes)?;
    Ok(admin_upload_file(admin, &path, kind, round_id)
        .await?
        .sha256)
}

async fn download(admin: &Connection, sha256: &str) -> anyhow::Result<Vec<u8>> {
    let mut stream = admin
        .operator()
        .download_artifact(pb::DownloadRequest {
            sha256: sha256.into(),
            offset: 0,
        })
        .await?
        .into_inner();
    let mut out = Vec::new();
    while let Some(msg) = stream.next().await {
        if let Some(pb::download_response::Msg::Chunk(c)) = msg?.msg {
            out.extend(c);
        }
    }
    Ok(out)
}

async fn artifacts(
    admin: &Connection,
    round_id: u64,
    kind: ArtifactKind,
) -> anyhow::Result<Vec<pb::ArtifactInfo>> {
    Ok(admin.operator_artifacts(round_id, kind).await?)
}

/// The cloud's seeded initial encoder E_0.
fn seeded_encoder() -> anyhow::Result<Vec<u8>> {
    let m = model();
    let trainer = parl_client::pipeline::generator::new_trainer(&m, 77)?;
    Ok(to_safetensors_bytes(&parameters_of(
        trainer.encoder_vars(),
    )?)?)
}

/// A GENERATED_IMAGE_SET of `n` RGB frames.
fn image_set(n: usize) -> anyhow::Result<Vec<u8>> {
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Image],
        height: H as u32,
        width: W as u32,
        frames: (0..n).map(|i| format!("aug{i}")).collect(),
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index)?;
    let env = parl_sim::environments::by_name("downtown").expect("built-in environment");
    let cfg = RecordingConfig {
        height: H as u32,
        width: W as u32,
        ..RecordingConfig::default()
    };
    for frame in record(&env, 9, n, cfg) {
        let mut png = Cursor::new(Vec::new());
        image::DynamicImage::ImageRgb8(frame.rgb).write_to(&mut png, image::ImageFormat::Png)?;
        writer.push_frame(&[png.get_ref()])?;
    }
    Ok(writer.finish()?)
}

/// An ASSISTED_POLICY: a fresh tiny PilotNet at the round's resolution.
fn assisted_policy() -> anyhow::Result<Vec<u8>> {
    let t = PolicyTrainer::new(
        &model().policy,
        AdamConfig::default(),
        5,
        &candle_core::Device::Cpu,
    )?;
    Ok(to_safetensors_bytes(&parameters_of(t.vars())?)?)
}

fn spawn_robot(conn: Connection, data: RobotData, cfg: PipelineConfig) -> RobotTask {
    tokio::spawn(async move { run_robot(&conn, "robot-a", data, &cfg).await })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_does_every_item_of_a_round() -> anyhow::Result<()> {
    let server = Server::start().await?;
    let admin = server.admin().await?;
    let scratch = tempfile::tempdir()?;
    let round_id = start_round(&admin).await?;
    let (client_id, conn) = server.robot("robot-a").await?;
    let data = robot_data(1, 3);
    let train_frames = data.train.len();
    let robot = spawn_robot(conn, data, pipeline(round_id, &scratch.path().join("work")));
    wait_joined(&admin, &robot, round_id, client_id).await?;

    // No shared encoder published yet: the queued item has no input, and the
    // robot fails it permanently instead of crashing.
    advance(&admin, round_id, RoundStage::GeneratorTraining).await?;
    let first = last_item(&admin, round_id, WorkKind::TrainGenerator).await?;
    assert!(first.inputs.is_empty());
    let first = settled(&admin, &robot, round_id, first.id).await?;
    assert_eq!(first.state, WorkState::Failed as i32);

    let e0 = seeded_encoder()?;
    let e0_sha = upload_cloud(
        &admin,
        scratch.path(),
        "e0",
        &e0,
        ArtifactKind::SharedEncoder,
        round_id,
    )
    .await?;
    let item = admin
        .operator()
        .create_work_item(pb::CreateWorkItemRequest {
            round_id,
            kind: WorkKind::TrainGenerator as i32,
            client_id,
            sub_round: 0,
            inputs: vec![e0_sha.clone()],
            params_json: r#"{"local_epochs": 2}"#.into(),
        })
        .await?
        .into_inner();
    let item = settled(&admin, &robot, round_id, item.id).await?;
    assert_eq!(item.state, WorkState::Done as i32);
    let updates = artifacts(&admin, round_id, ArtifactKind::EncoderUpdate).await?;
    assert_eq!(updates.len(), 1);
    assert_eq!(updates[0].owner_client_id, client_id);
    let update = download(&admin, &updates[0].sha256).await?;
    let specs = model().tensor_specs(ParameterSetKind::Encoder)?;
    let trained = validate_safetensors(&specs, &update)?;
    let initial = validate_safetensors(&specs, &e0)?;
    let moved: f32 = trained
        .iter()
        .map(|(k, t)| {
            (t - &initial[k])
                .and_then(|d| d.abs()?.sum_all()?.to_scalar::<f32>())
                .unwrap_or(0.0)
        })
        .sum();
    assert!(moved > 0.0, "the encoder update equals E_0");

    advance(&admin, round_id, RoundStage::Uploads).await?;
    let upload = last_item(&admin, round_id, WorkKind::UploadArtifacts).await?;
    assert_eq!(
        settled(&admin, &robot, round_id, upload.id).await?.state,
        WorkState::Done as i32
    );
    for kind in [
        ArtifactKind::StyleHead,
        ArtifactKind::Discriminator,
        ArtifactKind::MapBundle,
        ArtifactKind::DatasetStats,
        ArtifactKind::LocalPolicy,
        ArtifactKind::Metrics,
    ] {
        assert_eq!(
            artifacts(&admin, round_id, kind).await?.len(),
            1,
            "{kind:?}"
        );
    }
    let bundle = download(
        &admin,
        &artifacts(&admin, round_id, ArtifactKind::MapBundle).await?[0].sha256,
    )
    .await?;
    let mut splitter = parl_proto::bundle::BundleSplitter::new();
    splitter.feed(&bundle)?;
    let index = splitter.finish()?;
    assert_eq!(
        index.frames.len(),
        train_frames,
        "segmented frames are in the bundle too"
    );

    advance(&admin, round_id, RoundStage::Augmenting).await?;
    let set_sha = upload_cloud(
        &admin,
        scratch.path(),
        "set",
        &image_set(5)?,
        ArtifactKind::GeneratedImageSet,
        round_id,
    )
    .await?;
    advance(&admin, round_id, RoundStage::Labelling).await?;
    let label = admin
        .operator()
        .create_work_item(pb::CreateWorkItemRequest {
            round_id,
            kind: WorkKind::Label as i32,
            client_id,
            sub_round: 0,
            inputs: vec![set_sha.clone()],
            params_json: r#"{"frames": 5, "style_robot": 1, "first_map": 0}"#.into(),
        })
        .await?
        .into_inner();
    assert_eq!(
        settled(&admin, &robot, round_id, label.id).await?.state,
        WorkState::Done as i32
    );
    let pool =
        sqlx::SqlitePool::connect(&format!("sqlite://{}?mode=ro", server.db.display())).await?;
    let labels: Vec<(i64, f64)> = sqlx::query_as(
        "SELECT frame_index, torque FROM labels WHERE work_id = ? ORDER BY frame_index",
    )
    .bind(label.id as i64)
    .fetch_all(&pool)
    .await?;
    pool.close().await;
    assert_eq!(
        labels.iter().map(|l| l.0).collect::<Vec<_>>(),
        vec![0, 1, 2, 3, 4]
    );
    assert!(
        labels.iter().all(|l| (0.0..=1.0).contains(&l.1)),
        "{labels:?}"
    );

    advance(&admin, round_id, RoundStage::PolicyTraining).await?;
    upload_cloud(
        &admin,
        scratch.path(),
        "assisted",
        &assisted_policy()?,
        ArtifactKind::AssistedPolicy,
        round_id,
    )
    .await?;
    advance(&admin, round_id, RoundStage::FineTuning).await?;
    let tune = last_item(&admin, round_id, WorkKind::FineTune).await?;
    assert_eq!(
        settled(&admin, &robot, round_id, tune.id).await?.state,
        WorkState::Done as i32
    );
    // The cloud's FINE_TUNE with a rehearsal set: frames with a label are
    // mixed in, a null one is not; a set whose labels do not line up with
    // its frames fails the item instead of guessing.
    let assisted_sha = tune.inputs[0].clone();
    let rehearse = |labels: &str| pb::CreateWorkItemRequest {
        round_id,
        kind: WorkKind::FineTune as i32,
        client_id,
        sub_round: 0,
        inputs: vec![assisted_sha.clone(), set_sha.clone()],
        params_json: format!(
            r#"{{"epochs": 2, "rehearsal": {{"sets": [{{"sha256": "{set_sha}", "labels": {labels}}}]}}}}"#
        ),
    };
    let short = admin
        .operator()
        .create_work_item(rehearse("[0.5, 0.5]"))
        .await?
        .into_inner();
    assert_eq!(
        settled(&admin, &robot, round_id, short.id).await?.state,
        WorkState::Failed as i32
    );
    let rehearsed = admin
        .operator()
        .create_work_item(rehearse("[0.5, null, 0.4, 0.6, 0.55]"))
        .await?
        .into_inner();
    assert_eq!(
        settled(&admin, &robot, round_id, rehearsed.id).await?.state,
        WorkState::Done as i32
    );
    let mut policies = Vec::new();
    let mut rehearsal_frames = Vec::new();
    for m in artifacts(&admin, round_id, ArtifactKind::Metrics).await? {
        let v: serde_json::Value = serde_json::from_slice(&download(&admin, &m.sha256).await?)?;
        policies.push(v["policy"].as_str().unwrap_or_default().to_owned());
        if v["policy"] == "parl" {
            rehearsal_frames.push(v["rehearsal_frames"].as_u64());
            assert!(v["offline"]["overall"]["mae"].is_number(), "{v}");
            assert!(
                v["assisted_before_fine_tune"]["offline"]["overall"]["mae"].is_number(),
                "{v}"
            );
            assert!(v["closed_loop"]["overall_failure_rate"].is_number(), "{v}");
        }
    }
    policies.sort();
    assert_eq!(policies, vec!["local_il", "parl", "parl"]);
    rehearsal_frames.sort();
    assert_eq!(rehearsal_frames, vec![Some(0), Some(4)]);
    assert_eq!(
        artifacts(&admin, round_id, ArtifactKind::LocalPolicy)
            .await?
            .len(),
        3
    );

    advance(&admin, round_id, RoundStage::Closed).await?;
    let outcome = robot.await??;
    assert_eq!(outcome.final_stage, "ROUND_STAGE_CLOSED");
    assert_eq!(outcome.segmentation.as_ref().map(|s| s.segmented), Some(3));
    assert_eq!(outcome.generator.len(), 1);
    assert_eq!(outcome.generator[0].samples, train_frames);
    assert!(outcome.generator[0].l1.is_finite());
    assert_eq!(outcome.labels_answered, 5);
    let parl = outcome.parl.as_ref().expect("PARL scores");
    assert_eq!(parl.fine_tune_losses.len(), 2);
    assert!(outcome.closed_loop.is_some() && parl.closed_loop.is_some());
    assert!(outcome.resumed.is_empty());
    // ENCODER_UPDATE, 6 uploads, LOCAL_POLICY + METRICS of PARL twice.
    assert_eq!(outcome.uploads.len(), 11);
    for stage in [
        "local_il",
        "train_generator",
        "upload_artifacts",
        "label",
        "fine_tune",
    ] {
        assert!(
            outcome.seconds.contains_key(stage),
            "no seconds for {stage}: {:?}",
            outcome.seconds
        );
    }
    server.stop().await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_robot_resumes_without_redoing_local_il() -> anyhow::Result<()> {
    let server = Server::start().await?;
    let admin = server.admin().await?;
    let scratch = tempfile::tempdir()?;
    let work = scratch.path().join("work");
    let round_id = start_round(&admin).await?;
    let (client_id, conn) = server.robot("robot-a").await?;
    let e0_sha = upload_cloud(
        &admin,
        scratch.path(),
        "e0",
        &seeded_encoder()?,
        ArtifactKind::SharedEncoder,
        round_id,
    )
    .await?;

    // First run: local IL, then the generator sub-round, then it leaves.
    let cfg = PipelineConfig {
        leave_at: Some(RoundStage::GeneratorTraining),
        ..pipeline(round_id, &work)
    };
    let first = spawn_robot(conn.clone(), robot_data(2, 0), cfg);
    wait_joined(&admin, &first, round_id, client_id).await?;
    advance(&admin, round_id, RoundStage::GeneratorTraining).await?;
    let first = first.await??;
    assert_eq!(first.generator.len(), 1);
    assert_eq!(first.generator[0].encoder_in, e0_sha);
    assert!(first.resumed.is_empty());
    let checkpoint = work
        .join(format!("round-{round_id}"))
        .join("local_il_checkpoint")
        .join("policy.safetensors");
    let trained_at = std::fs::metadata(&checkpoint)?.modified()?;

    // The robot leases its UPLOAD_ARTIFACTS item and dies before answering:
    // the lease is still its own, so the server would not offer the item
    // again for minutes; the restarted robot must redo it from its record.
    advance(&admin, round_id, RoundStage::Uploads).await?;
    let leased = conn
        .robot()
        .poll_work(pb::PollWorkRequest { round_id })
        .await?
        .into_inner()
        .item
        .ok_or_else(|| anyhow::anyhow!("no UPLOAD_ARTIFACTS item to lease"))?;
    assert_eq!(leased.kind, WorkKind::UploadArtifacts as i32);
    let round_dir = work.join(format!("round-{round_id}"));
    let mut progress = Progress::load_or_new(&round_dir, round_id)?;
    progress.held = Some(HeldItem::from(&leased));
    progress.save(&round_dir)?;

    // Second run: local IL comes from the progress file, the sub-round's
    // head and discriminator from its checkpoint.
    let cfg = PipelineConfig {
        leave_at: Some(RoundStage::Uploads),
        ..pipeline(round_id, &work)
    };
    let robot = spawn_robot(conn, robot_data(2, 0), cfg);
    assert_eq!(
        settled(&admin, &robot, round_id, leased.id).await?.state,
        WorkState::Done as i32
    );
    let second = robot.await??;
    assert_eq!(second.resumed, vec!["local_il".to_owned()]);
    assert_eq!(std::fs::metadata(&checkpoint)?.modified()?, trained_at);
    assert_eq!(second.epoch_losses, first.epoch_losses);
    assert_eq!(second.offline, first.offline);
    assert_eq!(second.generator, first.generator);
    assert_eq!(
        artifacts(&admin, round_id, ArtifactKind::StyleHead)
            .await?
            .len(),
        1
    );
    assert!(second.seconds.contains_key("upload_artifacts"));
    server.stop().await
}

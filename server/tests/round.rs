//! The coordinator drives whole rounds through real gRPC with scripted
//! robots: the stage sequence, the cloud's artifacts, labels with their
//! provenance, reassignment of abandoned LABEL items, a restart mid-round,
//! and robots with no generator or half a style.

mod common;

use common::*;
use parl_dat::checkpoint::validate_safetensors;
use parl_dat::fedavg::fedavg;
use parl_dat::generator::Encoder;
use parl_proto::bundle::BundleSplitter;
use parl_proto::v1::{ArtifactKind, RoundStage, WorkKind, WorkState};
use parl_server::round::quality::QualityScores;

async fn json(server: &TestServer, round_id: u64, kind: ArtifactKind) -> serde_json::Value {
    let found = artifacts(server, round_id, kind).await;
    assert_eq!(found.len(), 1, "one {}", kind.as_str_name());
    assert_eq!(found[0].owner_client_id, 0, "made by the cloud");
    serde_json::from_slice(&admin_download(server, &found[0].sha256).await).expect("json")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_round_runs_from_open_to_closed() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    // Robot 2's discriminator rejects every image of its style. Robot 1's
    // would too, but it uploads a quality filter, which judges its style
    // instead: its class colours, threshold 0.
    let mut scripts: Vec<Script> = (0..3).map(Script::honest).collect();
    scripts[2].discriminator_score = 0.1;
    scripts[1].discriminator_score = 0.1;
    scripts[1].dataset_stats = Some(
        r#"{"frames": 7, "style_filter": {"colours": {"classes": [{"class": 0, "pixels": 99,
        "mean": [0.5, 0.5, 0.5], "covariance": [0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]}]},
        "threshold": 0.0, "quantile": 0.15, "calibration_paintings": 9}}"#
            .to_owned(),
    );
    let (round_id, ids, tasks) = robots_on_round(&server, round_config(3, 60), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    let logs = logs(tasks).await;
    assert_closed(&round);
    assert_eq!(stages(&round), FULL_ROUND.map(|s| s as i32).to_vec());

    // Shared encoders: the initial one, then the FedAvg of each sub-round.
    let encoders = artifacts(&server, round_id, ArtifactKind::SharedEncoder).await;
    assert_eq!(encoders.len(), 3);
    assert!(encoders.iter().all(|e| e.owner_client_id == 0));
    let specs = Encoder::tensor_specs(&model().generator).expect("specs");
    let updates = |sub_round: u32| {
        logs.iter()
            .flat_map(|l| l.updates.iter().filter(move |u| u.0 == sub_round))
            .map(|(_, _, samples)| *samples)
            .collect::<Vec<_>>()
    };
    assert_eq!(updates(0), vec![10, 20, 30]);
    let sets: Vec<_> = (0..3u64)
        .map(|i| (encoder_update(i * 100), 10 * (i + 1)))
        .collect();
    let expected = fedavg(&sets).expect("fedavg");
    let published =
        validate_safetensors(&specs, &admin_download(&server, &encoders[1].sha256).await)
            .expect("E_1");
    for (name, tensor) in &expected {
        let diff = (tensor - &published[name])
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|d| d.to_scalar::<f32>())
            .expect("diff");
        assert!(
            diff < 1e-6,
            "{name} differs from the weighted FedAvg by {diff}"
        );
    }
    for log in &logs {
        assert_eq!(
            log.encoders[&0], encoders[0].sha256,
            "sub-round 0 reads E_0"
        );
        assert_eq!(
            log.encoders[&1], encoders[1].sha256,
            "sub-round 1 reads E_1"
        );
    }
    let work = work_items(&server, round_id).await;
    let uploads: Vec<_> = work
        .iter()
        .filter(|w| w.kind == WorkKind::UploadArtifacts as i32)
        .collect();
    assert!(
        uploads
            .iter()
            .all(|w| w.inputs == vec![encoders[2].sha256.clone()])
    );

    // The augmented maps name their source; instances were inserted.
    let map_sets = artifacts(&server, round_id, ArtifactKind::AugmentedMapSet).await;
    assert_eq!(map_sets.len(), 1);
    let mut splitter = BundleSplitter::new();
    splitter
        .feed(&admin_download(&server, &map_sets[0].sha256).await)
        .expect("map set");
    let index = splitter.finish().expect("map set");
    assert_eq!(index.frames.len(), 15, "5 maps from each of 3 robots");
    assert_eq!(index.source.len(), 15);
    let robots: Vec<u64> = ids.iter().map(|(id, _)| *id).collect();
    assert_eq!(index.source[0].robot, robots[0]);
    assert_eq!(index.source[14].robot, robots[2]);
    assert_eq!(index.source[1].map, 1, "5 of 7 maps, evenly spaced");
    assert!(index.source.iter().any(|s| !s.inserted.is_empty()));
    assert_eq!(
        artifacts(&server, round_id, ArtifactKind::WhereWhat)
            .await
            .len(),
        1
    );

    // Quality scores per style; robot 2's style is filtered out.
    let scores = json(&server, round_id, ArtifactKind::QualityScores).await;
    assert_eq!(scores["map_set"], map_sets[0].sha256.as_str());
    assert_eq!(scores["encoder"], encoders[2].sha256.as_str());
    let styles = scores["styles"].as_array().expect("styles");
    assert_eq!(styles.len(), 3);
    assert_eq!(styles[0]["pass_rate"], 1.0);
    assert_eq!(styles[2]["pass_rate"], 0.0);
    assert_eq!(styles[0]["judge"], "discriminator");
    assert_eq!(styles[1]["judge"], "class_colours");
    assert_eq!(styles[1]["threshold"], 0.0);
    assert_eq!(styles[1]["pass_rate"], 1.0);
    assert!(
        styles[1]["scores"]
            .as_array()
            .expect("scores")
            .iter()
            .all(|s| s.as_f64().is_some_and(|s| (0.0..=1.0).contains(&s))),
        "shares of pixels in style"
    );
    assert_eq!(styles[1]["scores"].as_array().expect("scores").len(), 15);
    let image_sets = artifacts(&server, round_id, ArtifactKind::GeneratedImageSet).await;
    assert_eq!(
        image_sets.len(),
        3 * 4,
        "15 maps in tasks of at most 4, per style"
    );

    // LABEL items: one per image set, addressed to the style's robot.
    let labels: Vec<_> = work
        .iter()
        .filter(|w| w.kind == WorkKind::Label as i32)
        .collect();
    assert_eq!(labels.len(), 12);
    assert!(labels.iter().all(|w| w.state == WorkState::Done as i32));
    let params: serde_json::Value = serde_json::from_str(&labels[1].params_json).expect("params");
    assert_eq!(params["frames"], 4);
    assert_eq!(params["first_map"], 4);
    assert_eq!(params["style_robot"], robots[0]);
    assert_eq!(labels[1].client_id, robots[0]);

    // Aggregated labels: one vote per robot, provenance, the rule's torque.
    let label_set = json(&server, round_id, ArtifactKind::LabelSet).await;
    assert_eq!(label_set["kept"], 15);
    for (m, map) in label_set["maps"]
        .as_array()
        .expect("maps")
        .iter()
        .enumerate()
    {
        let votes = map["votes"].as_array().expect("votes");
        assert_eq!(votes.len(), 3, "map {m}: one vote per robot");
        let vote = &votes[0];
        assert_eq!(vote["robot"], robots[0]);
        let answer = &vote["answers"][0];
        assert!(answer["work_item"].as_u64().is_some());
        assert_eq!(answer["style_robot"], robots[0]);
        let label = map["label"].as_f64().expect("kept label") as f32;
        assert!(
            (label - rule_torque(m as u32) - 0.01).abs() < 1e-4,
            "map {m}: label {label} is the mean of the three robots' answers"
        );
    }

    let policy = artifacts(&server, round_id, ArtifactKind::AssistedPolicy).await;
    assert_eq!(policy.len(), 1);
    let fine_tunes: Vec<_> = work
        .iter()
        .filter(|w| w.kind == WorkKind::FineTune as i32)
        .collect();
    assert_eq!(fine_tunes.len(), 3);
    // Each robot rehearses the labelled maps painted in its own style: its
    // style's image sets are inputs, with the maps' labels where the
    // painting passed its filter (robot 2's style passed none).
    for tune in &fine_tunes {
        let style = styles
            .iter()
            .find(|s| s["style_robot"].as_u64() == Some(tune.client_id))
            .expect("a style per robot");
        let sets: Vec<&str> = style["image_sets"]
            .as_array()
            .expect("sets")
            .iter()
            .map(|s| s["sha256"].as_str().expect("sha"))
            .collect();
        assert_eq!(tune.inputs[0], policy[0].sha256);
        assert_eq!(tune.inputs[1..], sets[..]);
        let params: serde_json::Value = serde_json::from_str(&tune.params_json).expect("params");
        assert_eq!(params["epochs"], 2);
        let rehearsed: Vec<serde_json::Value> = params["rehearsal"]["sets"]
            .as_array()
            .expect("rehearsal sets")
            .iter()
            .flat_map(|s| s["labels"].as_array().expect("labels").clone())
            .collect();
        assert_eq!(rehearsed.len(), 15, "one slot per map");
        let passed = style["passed"].as_array().expect("passed");
        let own = format!("r{}/", tune.client_id);
        for (m, slot) in rehearsed.iter().enumerate() {
            let map = &label_set["maps"][m];
            let from_peer = !map["frame"].as_str().expect("frame").starts_with(&own);
            if passed[m] == true && from_peer {
                assert_eq!(*slot, map["label"], "map {m}");
            } else {
                assert!(slot.is_null(), "map {m}: failed the filter or own scene");
            }
        }
        assert!(
            rehearsed.iter().any(|s| !s.is_null()) || style["pass_rate"] == 0.0,
            "a robot whose style passed rehearses its peers' maps"
        );
    }
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abandoned_label_task_goes_to_another_robot() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..3).map(Script::honest).collect();
    scripts[1].abandon_a_label = true;
    let (round_id, ids, tasks) = robots_on_round(&server, round_config(3, 3), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    let logs = logs(tasks).await;
    assert_closed(&round);
    let abandoned = logs[1].abandoned.expect("robot 1 abandoned a LABEL item");
    let item = work_items(&server, round_id)
        .await
        .into_iter()
        .find(|w| w.id == abandoned)
        .expect("the abandoned item");
    assert_eq!(item.state, WorkState::Done as i32);
    assert_eq!(item.client_id, 0, "offered to every participant");
    assert!(item.attempt >= 2, "leased again after its lease expired");
    let answered_by: Vec<usize> = logs
        .iter()
        .enumerate()
        .filter(|(_, l)| l.labelled.contains(&abandoned))
        .map(|(i, _)| i)
        .collect();
    assert_eq!(answered_by.len(), 1);
    assert_ne!(answered_by[0], 1, "another robot answered it");
    // Its labels count as the answering robot's votes.
    let label_set = json(&server, round_id, ArtifactKind::LabelSet).await;
    let answerer = ids[answered_by[0]].0;
    let by_answerer = label_set["maps"]
        .as_array()
        .expect("maps")
        .iter()
        .flat_map(|m| m["votes"].as_array().cloned().unwrap_or_default())
        .filter(|v| v["robot"] == answerer)
        .flat_map(|v| v["answers"].as_array().cloned().unwrap_or_default())
        .any(|a| a["work_item"] == abandoned);
    assert!(by_answerer);
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_restarted_mid_round_finishes_it() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    // The robots hand in everything, then stop while the cloud augments.
    let scripts: Vec<Script> = (0..3)
        .map(|i| Script {
            stop_at: Some(RoundStage::Augmenting),
            ..Script::honest(i)
        })
        .collect();
    let (round_id, ids, tasks) = robots_on_round(&server, round_config(3, 60), scripts).await;
    // They stop on seeing AUGMENTING; the server goes down right after,
    // most likely in the middle of the cloud's augmentation.
    logs(tasks).await;
    server.stop().await;

    let server = TestServer::start(&db).await;
    let tasks = spawn_robots(
        &server,
        round_id,
        &ids,
        (0..3).map(Script::honest).collect(),
    );
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    logs(tasks).await;
    assert_closed(&round);
    assert_eq!(stages(&round), FULL_ROUND.map(|s| s as i32).to_vec());
    for kind in [
        ArtifactKind::AugmentedMapSet,
        ArtifactKind::WhereWhat,
        ArtifactKind::QualityScores,
        ArtifactKind::LabelSet,
        ArtifactKind::AssistedPolicy,
    ] {
        assert_eq!(
            artifacts(&server, round_id, kind).await.len(),
            1,
            "{} made once",
            kind.as_str_name()
        );
    }
    let labels = work_items(&server, round_id)
        .await
        .into_iter()
        .filter(|w| w.kind == WorkKind::Label as i32)
        .count();
    assert_eq!(labels, 12, "label tasks queued once");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_poisoning_robot_cannot_move_the_median_encoder_out_of_the_honest_range() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    // Robot 3 sends every encoder update times 1e4 and claims u64::MAX samples.
    let mut scripts: Vec<Script> = (0..4).map(Script::honest).collect();
    scripts[3].poison_encoder = Some(1e4);
    let config = parl_proto::v1::RoundConfig {
        encoder_aggregator: parl_proto::v1::EncoderAggregator::Median as i32,
        ..round_config(4, 60)
    };
    let (round_id, _, tasks) = robots_on_round(&server, config, scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    let logs = logs(tasks).await;
    assert_closed(&round);
    assert_eq!(logs[3].updates[0].2, u64::MAX);
    let encoders = artifacts(&server, round_id, ArtifactKind::SharedEncoder).await;
    let specs = Encoder::tensor_specs(&model().generator).expect("specs");
    let published =
        validate_safetensors(&specs, &admin_download(&server, &encoders[1].sha256).await)
            .expect("E_1");
    let honest: Vec<_> = (0..3u64).map(|i| encoder_update(i * 100)).collect();
    let mut checked = 0;
    for (name, tensor) in &published {
        let got = tensor
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("E_1");
        let columns: Vec<Vec<f32>> = honest
            .iter()
            .map(|h| {
                h[name]
                    .flatten_all()
                    .and_then(|t| t.to_vec1::<f32>())
                    .expect("honest")
            })
            .collect();
        for (c, v) in got.iter().enumerate() {
            let (lo, hi) = columns
                .iter()
                .map(|col| col[c])
                .fold((f32::MAX, f32::MIN), |(lo, hi), x| (lo.min(x), hi.max(x)));
            assert!(
                (lo - 1e-6..=hi + 1e-6).contains(v),
                "{name}[{c}] = {v}, honest updates span {lo}..{hi}"
            );
            checked += 1;
        }
    }
    assert!(checked > 0);
    // FedAvg of the same updates, even with the count clipped, follows the poison.
    let mut sets: Vec<_> = honest.into_iter().zip([10, 20, 30]).collect();
    let mut poisoned = encoder_update(300);
    for t in poisoned.values_mut() {
        *t = (&*t * 1e4).expect("scaled");
    }
    sets.push((poisoned, u64::MAX));
    let mean = fedavg(&sets).expect("fedavg");
    let far = mean.iter().any(|(name, t)| {
        let diff = (t - &published[name])
            .and_then(|d| d.abs())
            .and_then(|d| d.max_all())
            .and_then(|d| d.to_scalar::<f32>())
            .expect("diff");
        diff > 1.0
    });
    assert!(far, "the poison moves FedAvg far from the median");
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_item_that_fails_fails_the_round() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..2).map(Script::honest).collect();
    scripts[1].fail_generator = true;
    let (round_id, _, tasks) = robots_on_round(&server, round_config(2, 60), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    logs(tasks).await;
    assert_eq!(round.stage, RoundStage::Failed as i32);
    assert!(
        round
            .failure_reason
            .starts_with("ROUND_STAGE_GENERATOR_TRAINING: work item")
            && round.failure_reason.contains("WORK_KIND_TRAIN_GENERATOR")
            && round.failure_reason.contains("camera unplugged"),
        "{}",
        round.failure_reason
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_without_a_generator_is_painted_in_its_peers_styles() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..3).map(Script::honest).collect();
    scripts[2].style = Style::NoGenerator;
    let (round_id, ids, tasks) = robots_on_round(&server, round_config(3, 60), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    let logs = logs(tasks).await;
    assert_eq!(
        round.stage,
        RoundStage::Closed as i32,
        "{}",
        round.failure_reason
    );
    assert!(logs[2].updates.is_empty());
    let scores: QualityScores =
        serde_json::from_value(json(&server, round_id, ArtifactKind::QualityScores).await)
            .expect("QUALITY_SCORES");
    let styles: Vec<i64> = scores.styles.iter().map(|s| s.style_robot).collect();
    assert_eq!(styles, vec![ids[0].0 as i64, ids[1].0 as i64]);
    assert!(
        !logs[2].labelled.is_empty(),
        "it labels its peers' paintings"
    );
    server.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_style_head_without_its_discriminator_fails_the_round_naming_the_robot() {
    let (_dir, db) = database();
    let server = TestServer::start(&db).await;
    let mut scripts: Vec<Script> = (0..2).map(Script::honest).collect();
    scripts[1].style = Style::HeadOnly;
    let (round_id, ids, tasks) = robots_on_round(&server, round_config(2, 60), scripts).await;
    let round = wait_for_stage(&server, round_id, RoundStage::Closed).await;
    logs(tasks).await;
    assert_eq!(round.stage, RoundStage::Failed as i32);
    let robot = format!("robot {} completed work item", ids[1].0);
    assert!(
        round.failure_reason.contains(&robot)
            && round.failure_reason.contains("ARTIFACT_KIND_DISCRIMINATOR"),
        "{}",
        round.failure_reason
    );
    server.stop().await;
}

//! Contract tests of `parl.v1` against a real server on an ephemeral loopback
//! port. Every refused case asserts the status code and that nothing was
//! stored.

mod common;
mod security_common;

use std::time::Duration;

use common::*;
use futures::StreamExt;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, UploadHeader};
use security_common::{labelling_round, labelling_round_with, poll};
use tonic::Code;

#[tokio::test]
async fn register_issues_distinct_tokens_and_refuses_a_wrong_key() {
    let server = TestServer::start().await;
    let (a, token_a, conn_a) = server.robot("alpha").await;
    let (b, token_b, _) = server.robot("beta").await;
    assert_ne!(a, b);
    assert_eq!(token_a.len(), 64);
    assert_ne!(token_a, token_b);
    let me = who_am_i(&conn_a, "whoami").await;
    assert_eq!((me.client_id, me.name.as_str()), (a, "alpha"));

    // Only the hash of the token is stored.
    let pool = server.db().await;
    let stored: Vec<Vec<u8>> = sqlx::query_scalar("SELECT token_sha256 FROM robots")
        .fetch_all(&pool)
        .await
        .expect("q");
    assert!(
        stored
            .iter()
            .all(|h| h.len() == 32 && h.as_slice() != token_a.as_bytes())
    );

    let anonymous = server.connect(None).await;
    let wrong = anonymous
        .register("nope", "gamma")
        .await
        .expect_err("wrong key");
    assert_eq!(wrong.code(), Code::Unauthenticated);
    assert_eq!(server.count("robots").await, 2);
    server.stop().await;
}

#[tokio::test]
async fn every_auth_failure_is_unauthenticated() {
    let server = TestServer::start().await;
    let (_, token, _) = server.robot("alpha").await;
    let bad_tokens: [Option<&str>; 3] = [None, Some(&"0".repeat(64)), Some(ADMIN_TOKEN)];
    for token in bad_tokens {
        let conn = server.connect(token).await;
        let status = conn
            .robot()
            .who_am_i(pb::WhoAmIRequest {})
            .await
            .expect_err("refused");
        assert_eq!(
            status.code(),
            Code::Unauthenticated,
            "robot call with {token:?}"
        );
        let status = upload(&conn, ArtifactKind::Metrics, 0, b"{}")
            .await
            .expect_err("refused");
        assert_eq!(status.code(), Code::Unauthenticated);
        let status = conn
            .robot()
            .poll_work(pb::PollWorkRequest { round_id: 0 })
            .await
            .expect_err("refused");
        assert_eq!(status.code(), Code::Unauthenticated);
    }
    // Malformed metadata (not "Bearer <token>").
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .expect("url")
        .connect()
        .await
        .expect("c");
    let mut raw = pb::parl_client::ParlClient::new(channel.clone());
    let mut request = tonic::Request::new(pb::WhoAmIRequest {});
    request
        .metadata_mut()
        .insert("authorization", token.parse().expect("ascii"));
    assert_eq!(
        raw.who_am_i(request).await.expect_err("no scheme").code(),
        Code::Unauthenticated
    );

    // Admin calls need the admin token: none, a robot's, a wrong one.
    let robot_tokens: [Option<&str>; 3] = [None, Some(&token), Some("wrong")];
    for token in robot_tokens {
        let conn = server.connect(token).await;
        let status = conn
            .operator()
            .start_round(pb::StartRoundRequest { config: None })
            .await
            .expect_err("refused");
        assert_eq!(
            status.code(),
            Code::Unauthenticated,
            "admin call with {token:?}"
        );
    }
    assert_eq!(server.count("rounds").await, 0);
    server.assert_nothing_stored().await;
    server.stop().await;
}

#[tokio::test]
async fn ten_mib_upload_in_chunks_downloads_identical_and_is_stored_once() {
    let server = TestServer::start().await;
    let (id, _, conn) = server.robot("alpha").await;
    let bytes = safetensors(&[("w", &[10 * 256, 1024])]); // 10 MiB of F32 + header
    let messages = upload_messages(ArtifactKind::EncoderUpdate, 0, &bytes, 300_000);
    let messages = futures::stream::iter(messages);
    let response = ok(conn.robot().upload_artifact(messages), "upload").await;
    let info = response.artifact.expect("info");
    assert_eq!(
        (info.size, info.owner_client_id, response.deduplicated),
        (bytes.len() as u64, id, false)
    );
    assert_eq!(info.sha256, sha256_hex(&bytes));

    let (got_info, got) = download(&conn, &info.sha256).await.expect("download");
    assert_eq!(got_info.sha256, info.sha256);
    assert!(got == bytes, "downloaded bytes differ");

    // Resume a download from an offset.
    let request = pb::DownloadRequest {
        sha256: info.sha256.clone(),
        offset: 5_000_001,
    };
    let mut stream = ok(conn.robot().download_artifact(request), "download").await;
    let mut tail = Vec::new();
    while let Some(message) = stream.next().await {
        if let Some(pb::download_response::Msg::Chunk(c)) = message.expect("msg").msg {
            assert!(c.len() <= parl_proto::MAX_CHUNK_BYTES);
            tail.extend_from_slice(&c);
        }
    }
    assert!(tail == bytes[5_000_001..]);

    // The same content from another robot is stored once, referenced twice.
    let (_, _, other) = server.robot("beta").await;
    let again = upload(&other, ArtifactKind::EncoderUpdate, 0, &bytes)
        .await
        .expect("upload");
    assert!(again.deduplicated);
    assert_eq!(server.count("blobs").await, 1);
    assert_eq!(server.count("artifacts").await, 2);
    assert_eq!(server.count("uploads").await, 1);
    server.stop().await;
}

async fn assert_refused(
    server: &TestServer,
    messages: Vec<pb::UploadRequest>,
    code: Code,
) -> tonic::Status {
    let (_, _, conn) = server.robot("uploader").await;
    let status = conn
        .robot()
        .upload_artifact(futures::stream::iter(messages))
        .await
        .expect_err("refused");
    assert_eq!(status.code(), code, "{status:?}");
    server.assert_nothing_stored().await;
    status
}

#[tokio::test]
async fn wrong_sha256_is_refused_and_nothing_is_stored() {
    let server = TestServer::start().await;
    let bytes = random_bytes(3 << 20, 1);
    let header = UploadHeader {
        kind: ArtifactKind::Metrics as i32,
        round_id: 0,
        total_size: bytes.len() as u64,
        sha256: sha256_hex(b"something else"),
        offset: 0,
    };
    let status = assert_refused(
        &server,
        upload_messages_with(header, &bytes, 1 << 20),
        Code::InvalidArgument,
    )
    .await;
    assert!(status.message().contains("SHA-256"), "{}", status.message());
    server.stop().await;
}

#[tokio::test]
/// A stream that ends early is refused and nothing of it is visible; since a robot that is
/// cut off can look exactly like this to the server, its staged bytes stay resumable.
async fn truncated_stream_is_refused_invisible_and_resumable() {
    let server = TestServer::start().await;
    let (_, _, conn) = server.robot("uploader").await;
    let bytes = safetensors(&[("w", &[512, 1024])]);
    let mut messages = upload_messages(ArtifactKind::StyleHead, 0, &bytes, 1 << 20);
    let last = messages.pop().expect("a last chunk");
    let status = conn
        .robot()
        .upload_artifact(futures::stream::iter(messages))
        .await
        .expect_err("refused");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(
        status.message().contains("ended after"),
        "{}",
        status.message()
    );
    for table in ["blobs", "artifacts"] {
        assert_eq!(
            server.count(table).await,
            0,
            "table {table} should be empty"
        );
    }
    let sha = sha256_hex(&bytes);
    let pending = conn
        .robot()
        .get_upload_status(pb::GetUploadStatusRequest {
            sha256: sha.clone(),
            kind: ArtifactKind::StyleHead as i32,
            round_id: 0,
        })
        .await
        .expect("status")
        .into_inner();
    let pb::UploadRequest {
        msg: Some(pb::upload_request::Msg::Chunk(last)),
    } = last
    else {
        panic!("the last message is a chunk");
    };
    assert_eq!(pending.committed_offset, (bytes.len() - last.len()) as u64);
    let resume = UploadHeader {
        kind: ArtifactKind::StyleHead as i32,
        round_id: 0,
        total_size: bytes.len() as u64,
        sha256: sha.clone(),
        offset: pending.committed_offset,
    };
    let done = conn
        .robot()
        .upload_artifact(futures::stream::iter(upload_messages_with(
            resume,
            &last,
            1 << 20,
        )))
        .await
        .expect("resumed")
        .into_inner();
    assert_eq!(done.artifact.expect("info").sha256, sha);
    server.stop().await;
}

#[tokio::test]
async fn oversize_is_resource_exhausted_and_nothing_is_stored() {
    let server = TestServer::start_with(|c| {
        c.size_caps.by_kind.insert("metrics".into(), 1024);
    })
    .await;
    let bytes = format!("{{\"x\": \"{}\"}}", "a".repeat(2000)).into_bytes();
    assert_refused(
        &server,
        upload_messages(ArtifactKind::Metrics, 0, &bytes, 512),
        Code::ResourceExhausted,
    )
    .await;

    // A stream carrying more than it declared is refused too.
    let mut header_lies = upload_messages(ArtifactKind::Metrics, 0, &bytes[..500], 512);
    header_lies.extend(
        upload_messages(ArtifactKind::Metrics, 0, &bytes[500..1000], 512)
            .into_iter()
            .skip(1),
    );
    assert_refused(&server, header_lies, Code::InvalidArgument).await;

    // Chunks above 1 MiB are refused.
    let big = random_bytes((1 << 20) + 1, 2);
    assert_refused(
        &server,
        upload_messages(ArtifactKind::EncoderUpdate, 0, &big, big.len()),
        Code::InvalidArgument,
    )
    .await;
    server.stop().await;
}

#[tokio::test]
async fn bad_safetensors_and_missing_tensors_are_refused() {
    let server = TestServer::start_with(|c| {
        c.model_specs.insert(
            ArtifactKind::StyleHead,
            "head.conv.weight",
            vec![3, 32, 7, 7],
        );
    })
    .await;
    let garbage = random_bytes(4096, 3);
    assert_refused(
        &server,
        upload_messages(ArtifactKind::StyleHead, 0, &garbage, 1000),
        Code::InvalidArgument,
    )
    .await;

    let wrong_shape = safetensors(&[("head.conv.weight", &[3, 32, 3, 3])]);
    let status = assert_refused(
        &server,
        upload_messages(ArtifactKind::StyleHead, 0, &wrong_shape, 1000),
        Code::InvalidArgument,
    )
    .await;
    assert!(
        status.message().contains("head.conv.weight"),
        "{}",
        status.message()
    );

    let missing = safetensors(&[("other", &[4])]);
    assert_refused(
        &server,
        upload_messages(ArtifactKind::StyleHead, 0, &missing, 1000),
        Code::InvalidArgument,
    )
    .await;

    let (_, _, conn) = server.robot("good").await;
    let good = safetensors(&[
        ("head.conv.weight", &[3, 32, 7, 7]),
        ("head.conv.bias", &[3]),
    ]);
    upload(&conn, ArtifactKind::StyleHead, 0, &good)
        .await
        .expect("valid head");
    server.stop().await;
}

/// Inside a round, a model upload must hold exactly the tensors of the round's model preset
/// at its resolution, as `parl-dat` defines them.
#[tokio::test]
async fn round_uploads_are_checked_against_the_rounds_model() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let mut ops = admin.operator();
    let status = ops
        .start_round(pb::StartRoundRequest {
            config: Some(pb::RoundConfig {
                model_preset: "enormous".into(),
                ..Default::default()
            }),
        })
        .await
        .expect_err("unknown preset");
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(
        status.message().contains("enormous"),
        "{}",
        status.message()
    );

    let (height, width) = (16, 32);
    let round = ops
        .start_round(pb::StartRoundRequest {
            config: Some(pb::RoundConfig {
                model_preset: "tiny".into(),
                image_height: height,
                image_width: width,
                ..Default::default()
            }),
        })
        .await
        .expect("start")
        .into_inner();
    let model = parl_dat::Config::tiny().at_resolution(height as usize, width as usize);
    let head_specs = model
        .tensor_specs(parl_dat::ParameterSetKind::StyleHead)
        .expect("head specs");
    let shapes: Vec<(String, Vec<u64>)> = head_specs
        .iter()
        .map(|(name, shape)| (name.clone(), shape.iter().map(|&d| d as u64).collect()))
        .collect();
    let tensors = |skip: usize| -> Vec<u8> {
        let kept: Vec<(&str, &[u64])> = shapes
            .iter()
            .skip(skip)
            .map(|(n, s)| (n.as_str(), s.as_slice()))
            .collect();
        safetensors(&kept)
    };

    // Uploads to a round need its participants.
    let (_, _, conn) = server.robot("painter").await;
    conn.robot()
        .join_round(pb::JoinRoundRequest { round_id: round.id })
        .await
        .expect("join");
    let missing_one = tensors(1);
    let status = conn
        .robot()
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::StyleHead,
            round.id,
            &missing_one,
            4096,
        )))
        .await
        .expect_err("refused");
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    server.assert_nothing_stored().await;
    assert!(
        status.message().contains(&shapes[0].0),
        "{}",
        status.message()
    );

    upload(&conn, ArtifactKind::StyleHead, round.id, &tensors(0))
        .await
        .expect("a head of the round's model");
    server.stop().await;
}

#[tokio::test]
async fn map_bundles_are_validated_per_png() {
    let server = TestServer::start().await;
    let bad = map_bundle(3, Some(42));
    let status = assert_refused(
        &server,
        upload_messages(ArtifactKind::MapBundle, 0, &bad, 700),
        Code::InvalidArgument,
    )
    .await;
    assert!(
        status.message().contains("invalid class id 42"),
        "{}",
        status.message()
    );

    let not_png = {
        let mut b = map_bundle(1, None);
        let at = b
            .windows(4)
            .position(|w| w == b"IHDR")
            .expect("a PNG header");
        b[at..at + 4].copy_from_slice(b"XXXX");
        b
    };
    assert_refused(
        &server,
        upload_messages(ArtifactKind::MapBundle, 0, &not_png, 700),
        Code::InvalidArgument,
    )
    .await;

    let (_, _, conn) = server.robot("maps").await;
    let good = map_bundle(3, None);
    upload(&conn, ArtifactKind::MapBundle, 0, &good)
        .await
        .expect("valid bundle");
    let metrics = br#"{"torque_mae": 0.05, "per_task": {"turn": 0.1}}"#;
    upload(&conn, ArtifactKind::Metrics, 0, metrics)
        .await
        .expect("valid metrics");
    server.stop().await;
}

#[tokio::test]
async fn upload_resumes_after_a_dropped_stream() {
    let server = TestServer::start().await;
    let (_, _, conn) = server.robot("alpha").await;
    let bytes = safetensors(&[("w", &[5 * 256, 1024])]);
    let sha = sha256_hex(&bytes);
    let kind = ArtifactKind::EncoderUpdate;
    let status_req = pb::GetUploadStatusRequest {
        sha256: sha.clone(),
        kind: kind as i32,
        round_id: 0,
    };

    // Send the header and 3 chunks, then stall and drop the call.
    let first: Vec<_> = upload_messages(kind, 0, &bytes, 1 << 20)
        .into_iter()
        .take(4)
        .collect();
    let stalled = futures::stream::iter(first).chain(futures::stream::pending());
    let mut client = conn.robot();
    let call = tokio::spawn(async move { client.upload_artifact(stalled).await });
    let mut committed = 0;
    for _ in 0..200 {
        committed = conn
            .robot()
            .get_upload_status(status_req.clone())
            .await
            .expect("status")
            .into_inner()
            .committed_offset;
        if committed == 3 << 20 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(committed, 3 << 20);
    call.abort();
    let _ = call.await;
    assert_eq!(
        server.count("artifacts").await,
        0,
        "a broken upload is not visible"
    );

    // A wrong resume offset is refused; the staged bytes survive.
    let wrong = UploadHeader {
        kind: kind as i32,
        round_id: 0,
        total_size: bytes.len() as u64,
        sha256: sha.clone(),
        offset: 1 << 20,
    };
    let status = loop {
        // The server may still be tearing down the aborted call (ABORTED).
        let status = conn
            .robot()
            .upload_artifact(futures::stream::iter(upload_messages_with(
                wrong.clone(),
                &bytes[1 << 20..],
                1 << 20,
            )))
            .await
            .expect_err("wrong offset");
        if status.code() != Code::Aborted {
            break status;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");

    let resume = UploadHeader {
        offset: committed,
        ..wrong
    };
    let rest = upload_messages_with(resume, &bytes[committed as usize..], 1 << 20);
    let done = conn
        .robot()
        .upload_artifact(futures::stream::iter(rest))
        .await
        .expect("resumed")
        .into_inner();
    assert_eq!(done.artifact.expect("info").sha256, sha);
    let (_, got) = download(&conn, &sha).await.expect("download");
    assert!(got == bytes);
    let after = conn
        .robot()
        .get_upload_status(status_req)
        .await
        .expect("status")
        .into_inner();
    assert!(after.committed && after.committed_offset == 0);

    // The library's resumable upload of a file skips the committed one.
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("enc.safetensors");
    std::fs::write(&path, &bytes).expect("write");
    let again = parl_client::upload_file(&conn, &path, kind, 0)
        .await
        .expect("upload_file");
    assert!(again.deduplicated);
    let out = dir.path().join("out.safetensors");
    parl_client::download_to_file(&conn, &sha, &out)
        .await
        .expect("download_to_file");
    assert!(std::fs::read(&out).expect("read") == bytes);

    // Byte progress: a fresh upload ends at its size; a download resumed
    // from a partial file starts at what the file holds and ends at the size.
    let note = dir.path().join("note.json");
    let json = format!(r#"{{"note": "{}"}}"#, "a".repeat(2 << 20));
    std::fs::write(&note, &json).expect("write");
    let bar = indicatif::ProgressBar::hidden();
    let uploaded =
        parl_client::upload_file_with_progress(&conn, &note, ArtifactKind::Metrics, 0, &bar)
            .await
            .expect("upload with progress");
    assert!(!uploaded.deduplicated);
    assert_eq!(
        (bar.position(), bar.length()),
        (json.len() as u64, Some(json.len() as u64))
    );
    let json_sha = uploaded.artifact.expect("info").sha256;
    let resumed = dir.path().join("resumed.json");
    std::fs::write(resumed.with_extension("part"), &json.as_bytes()[..1 << 20]).expect("part");
    let bar = indicatif::ProgressBar::hidden();
    parl_client::download_to_file_with_progress(&conn, &json_sha, &resumed, &bar)
        .await
        .expect("resumed download with progress");
    assert!(std::fs::read(&resumed).expect("read") == json.as_bytes());
    assert_eq!(
        (bar.position(), bar.length()),
        (json.len() as u64, Some(json.len() as u64))
    );
    server.stop().await;
}

#[tokio::test]
async fn another_robots_artifact_is_permission_denied() {
    let server = TestServer::start().await;
    let (_, _, alice) = server.robot("alice").await;
    let (_, _, bob) = server.robot("bob").await;
    let head = safetensors(&[("h", &[8])]);
    let sha = uploaded(&alice, ArtifactKind::StyleHead, 0, &head).await;

    let status = download(&bob, &sha).await.expect_err("private");
    assert_eq!(status.code(), Code::PermissionDenied);
    let status = bob
        .robot()
        .get_artifact(pb::GetArtifactRequest {
            sha256: sha.clone(),
        })
        .await
        .expect_err("private");
    assert_eq!(status.code(), Code::PermissionDenied);
    let status = download(&bob, &"0".repeat(64)).await.expect_err("unknown");
    assert_eq!(status.code(), Code::NotFound);
    assert!(
        bob.robot()
            .list_artifacts(pb::ListArtifactsRequest::default())
            .await
            .expect("list")
            .into_inner()
            .artifacts
            .is_empty()
    );

    // Cloud-made shared artifacts are readable by every robot.
    let encoder = safetensors(&[("e", &[16])]);
    let messages = upload_messages(ArtifactKind::SharedEncoder, 0, &encoder, 1 << 20);
    let admin = server.admin().await;
    let shared = admin
        .operator()
        .upload_artifact(futures::stream::iter(messages))
        .await
        .expect("admin upload")
        .into_inner();
    let (_, got) = download(&bob, &shared.artifact.expect("info").sha256)
        .await
        .expect("shared");
    assert!(got == encoder);
    server.stop().await;
}

#[tokio::test]
async fn rounds_move_only_forward_and_illegal_transitions_fail_precondition() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let mut ops = admin.operator();
    let config = pb::RoundConfig {
        min_robots: 1,
        ..Default::default()
    };
    let round = start_round_with(&admin, config).await;
    assert_eq!(round.stage, RoundStage::Open as i32);
    assert_eq!(round.config.expect("config").generator_sub_rounds, 3);

    let advance = |to: RoundStage| pb::AdvanceRoundRequest {
        round_id: round.id,
        to: to as i32,
        reason: String::new(),
    };
    // Skipping a stage, and leaving OPEN without enough robots, are refused.
    let status = ops
        .advance_round(advance(RoundStage::Uploads))
        .await
        .expect_err("skip");
    assert_eq!(status.code(), Code::FailedPrecondition);
    let status = ops
        .advance_round(advance(RoundStage::GeneratorTraining))
        .await
        .expect_err("no robots");
    assert_eq!(status.code(), Code::FailedPrecondition);

    let (_, _, robot) = server.robot("alpha").await;
    robot
        .robot()
        .join_round(pb::JoinRoundRequest { round_id: round.id })
        .await
        .expect("join");
    let moved = ops
        .advance_round(advance(RoundStage::GeneratorTraining))
        .await
        .expect("advance")
        .into_inner();
    assert_eq!(moved.stage, RoundStage::GeneratorTraining as i32);
    assert_eq!(moved.history.len(), 2);

    // Back to OPEN is illegal; nothing changed in the database.
    let status = ops
        .advance_round(advance(RoundStage::Open))
        .await
        .expect_err("backwards");
    assert_eq!(status.code(), Code::FailedPrecondition);
    let pool = server.db().await;
    let stage: i32 = sqlx::query_scalar("SELECT stage FROM rounds WHERE id = ?")
        .bind(round.id as i64)
        .fetch_one(&pool)
        .await
        .expect("q");
    assert_eq!(stage, RoundStage::GeneratorTraining as i32);
    assert_eq!(server.count("round_transitions").await, 2);

    // Joining a round past OPEN is refused.
    let (_, _, late) = server.robot("late").await;
    let status = late
        .robot()
        .join_round(pb::JoinRoundRequest { round_id: round.id })
        .await
        .expect_err("late");
    assert_eq!(status.code(), Code::FailedPrecondition);

    // FAILED needs a reason, then is terminal.
    let status = ops
        .advance_round(advance(RoundStage::Failed))
        .await
        .expect_err("no reason");
    assert_eq!(status.code(), Code::InvalidArgument);
    let failed = ops
        .advance_round(pb::AdvanceRoundRequest {
            reason: "operator abort".into(),
            ..advance(RoundStage::Failed)
        })
        .await
        .expect("fail")
        .into_inner();
    assert_eq!(
        (failed.stage, failed.failure_reason.as_str()),
        (RoundStage::Failed as i32, "operator abort")
    );
    let status = ops
        .advance_round(advance(RoundStage::Uploads))
        .await
        .expect_err("terminal");
    assert_eq!(status.code(), Code::FailedPrecondition);
    server.stop().await;
}

#[tokio::test]
async fn expired_leases_are_offered_again_and_completion_needs_the_lease() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let mut ops = admin.operator();
    let config = pb::RoundConfig {
        lease_seconds: 1,
        ..Default::default()
    };
    let round = start_round_with(&admin, config).await;
    let (_, _, robot) = server.robot("alpha").await;
    let mut client = robot.robot();
    client
        .join_round(pb::JoinRoundRequest { round_id: round.id })
        .await
        .expect("join");

    // Subscribe before there is work; the transition queues one item.
    let mut work = client
        .subscribe(pb::SubscribeRequest { round_id: round.id })
        .await
        .expect("subscribe")
        .into_inner();
    ops.advance_round(pb::AdvanceRoundRequest {
        round_id: round.id,
        to: RoundStage::GeneratorTraining as i32,
        reason: String::new(),
    })
    .await
    .expect("advance");
    let first = tokio::time::timeout(Duration::from_secs(5), work.next())
        .await
        .expect("item in time")
        .expect("item")
        .expect("ok");
    assert_eq!(
        (first.kind, first.attempt, first.state),
        (
            pb::WorkKind::TrainGenerator as i32,
            1,
            pb::WorkState::Leased as i32
        )
    );

    // Not completed within the lease: offered again.
    let again = tokio::time::timeout(Duration::from_secs(5), work.next())
        .await
        .expect("re-offer in time")
        .expect("item")
        .expect("ok");
    assert_eq!((again.id, again.attempt), (first.id, 2));
    drop(work);

    // Completing needs an output the robot uploaded and the lease.
    let bogus = pb::CompleteWorkRequest {
        work_id: again.id,
        outputs: vec!["0".repeat(64)],
        result_json: String::new(),
    };
    assert_eq!(
        client
            .complete_work(bogus)
            .await
            .expect_err("bogus output")
            .code(),
        Code::InvalidArgument
    );
    let sha = uploaded(&robot, ArtifactKind::Metrics, round.id, br#"{"loss": 0.5}"#).await;
    let done = client
        .complete_work(pb::CompleteWorkRequest {
            work_id: again.id,
            outputs: vec![sha],
            result_json: r#"{"samples": 10}"#.into(),
        })
        .await
        .expect("complete")
        .into_inner();
    assert_eq!(done.item.expect("item").state, pb::WorkState::Done as i32);
    let status = client
        .complete_work(pb::CompleteWorkRequest {
            work_id: again.id,
            outputs: vec![],
            result_json: String::new(),
        })
        .await
        .expect_err("twice");
    assert_eq!(status.code(), Code::FailedPrecondition);
    let polled = client
        .poll_work(pb::PollWorkRequest { round_id: round.id })
        .await
        .expect("poll")
        .into_inner();
    assert!(polled.item.is_none());
    server.stop().await;
}

/// An idle subscriber is woken by no timer: a lease another robot lets
/// lapse reaches it when the lease runs out, not before.
#[tokio::test]
async fn a_lease_another_robot_lets_lapse_reaches_an_idle_subscriber() {
    let server = TestServer::start().await;
    let (_, _, holder) = server.robot("holder").await;
    let (_, _, waiter) = server.robot("waiter").await;
    let config = pb::RoundConfig {
        lease_seconds: 1,
        ..Default::default()
    };
    let (round, _) = labelling_round_with(&server, &[&holder, &waiter], 2, config).await;
    let held = holder
        .robot()
        .poll_work(pb::PollWorkRequest { round_id: round })
        .await
        .expect("poll")
        .into_inner()
        .item
        .expect("the holder leases the task");
    let mut stream = waiter
        .robot()
        .subscribe(pb::SubscribeRequest { round_id: round })
        .await
        .expect("subscribe")
        .into_inner();
    let item = tokio::time::timeout(Duration::from_secs(5), stream.next())
        .await
        .expect("offered once the lease ran out")
        .expect("item")
        .expect("ok");
    assert_eq!((item.id, item.attempt), (held.id, 2));
    assert!(
        item.lease_expires_at_ms >= held.lease_expires_at_ms + 1000,
        "leased again only after the first lease ended"
    );
    server.stop().await;
}

#[tokio::test]
async fn labelling_tasks_expose_their_images_and_take_valid_labels() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let mut ops = admin.operator();
    let round = start_round(&admin).await;
    let (_, _, robot) = server.robot("labeller").await;
    let (_, _, other) = server.robot("other").await;
    let mut client = robot.robot();
    join(&robot, round).await;
    advance_to(&admin, round, &TO_LABELLING).await;
    // A cloud-made image set (layer "image") for a 2-frame task.
    let images = image_set(2);
    let set = admin_upload(&admin, ArtifactKind::GeneratedImageSet, round, &images).await;
    assert_eq!(
        download(&robot, &set)
            .await
            .expect_err("not leased yet")
            .code(),
        Code::PermissionDenied
    );
    ops.create_work_item(pb::CreateWorkItemRequest {
        round_id: round,
        kind: pb::WorkKind::Label as i32,
        inputs: vec![set.clone()],
        params_json: r#"{"frames": 2}"#.into(),
        ..Default::default()
    })
    .await
    .expect("task");
    let task = client
        .poll_work(pb::PollWorkRequest { round_id: round })
        .await
        .expect("poll")
        .into_inner()
        .item
        .expect("task");
    let (_, got) = download(&robot, &set)
        .await
        .expect("leased input is readable");
    assert!(got == images);
    assert_eq!(
        download(&other, &set)
            .await
            .expect_err("not a participant")
            .code(),
        Code::PermissionDenied
    );

    let label = |frame_index, torque| pb::Label {
        frame_index,
        torque,
    };
    for bad in [
        vec![label(0, 0.4), label(0, 0.5)],
        vec![label(2, 0.5)],
        vec![label(0, 1.5)],
    ] {
        let status = client
            .submit_labels(pb::SubmitLabelsRequest {
                work_id: task.id,
                labels: bad,
            })
            .await
            .expect_err("bad");
        assert_eq!(status.code(), Code::InvalidArgument);
    }
    assert_eq!(server.count("labels").await, 0);
    let ok = client
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: vec![label(0, 0.4), label(1, 0.6)],
        })
        .await
        .expect("labels")
        .into_inner();
    assert_eq!(ok.accepted, 2);
    assert_eq!(server.count("labels").await, 2);
    server.stop().await;
}

#[tokio::test]
async fn health_is_served() {
    let server = TestServer::start().await;
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .expect("url")
        .connect()
        .await
        .expect("c");
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "parl.v1.Parl".into(),
        })
        .await
        .expect("health")
        .into_inner();
    assert_eq!(
        status.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    server.stop().await;
}

/// The services one `ListServices` over `grpc.reflection.<version>` names. A macro, not a
/// function: v1 and v1alpha are the same messages generated into two modules.
macro_rules! reflected_services {
    ($version:ident, $channel:expr) => {{
        use tonic_reflection::pb::$version::{
            ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        };
        let request = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut responses = ServerReflectionClient::new($channel)
            .server_reflection_info(futures::stream::iter([request]))
            .await
            .expect(concat!("reflection ", stringify!($version)))
            .into_inner();
        let response = responses.next().await.expect("one").expect("ok");
        let Some(MessageResponse::ListServicesResponse(list)) = response.message_response else {
            panic!("unexpected {response:?}")
        };
        list.service
            .into_iter()
            .map(|s| s.name)
            .collect::<Vec<String>>()
    }};
}

#[tokio::test]
async fn reflection_v1_and_v1alpha_list_every_service() {
    let server = TestServer::start().await;
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .expect("url")
        .connect()
        .await
        .expect("c");
    let mut v1 = reflected_services!(v1, channel.clone());
    // The only version Python's grpcio-reflection speaks.
    let mut v1alpha = reflected_services!(v1alpha, channel);
    for expected in [
        "parl.v1.Parl",
        "parl.v1.Admin",
        "grpc.health.v1.Health",
        "grpc.reflection.v1.ServerReflection",
        "grpc.reflection.v1alpha.ServerReflection",
    ] {
        assert!(v1.iter().any(|name| name == expected), "v1: {v1:?}");
        assert!(
            v1alpha.iter().any(|name| name == expected),
            "v1alpha: {v1alpha:?}"
        );
    }
    // One server, one descriptor set: both versions answer alike.
    v1.sort();
    v1alpha.sort();
    assert_eq!(v1, v1alpha);
    server.stop().await;
}

#[tokio::test]
async fn the_metrics_page_counts_rounds_streams_leases_bytes_and_refused_uploads() {
    let server = TestServer::start_with_metrics(|_| {}).await;
    let page_at = server.metrics.expect("a metrics address");
    let (_, _, robot) = server.robot("alice").await;

    let metrics_json = br#"{"loss": 0.5}"#;
    let sha = upload(&robot, ArtifactKind::Metrics, 0, metrics_json)
        .await
        .expect("upload")
        .artifact
        .expect("info")
        .sha256;
    download(&robot, &sha).await.expect("download");
    let refused = upload(&robot, ArtifactKind::Metrics, 0, b"not json").await;
    assert_eq!(refused.expect_err("not JSON").code(), Code::InvalidArgument);

    let frames = 2;
    let (round, _) = labelling_round(&server, &[&robot], frames).await;
    poll(&robot, round).await.expect("a lease");
    let _subscribed = robot
        .robot()
        .subscribe(pb::SubscribeRequest { round_id: round })
        .await
        .expect("subscribe");

    let (content_type, page) = scrape_metrics(page_at).await;
    assert_eq!(content_type, "text/plain; version=0.0.4; charset=utf-8");
    assert_eq!(metric(&page, "parl_rounds{stage=\"LABELLING\"}"), 1.0);
    assert_eq!(metric(&page, "parl_rounds{stage=\"OPEN\"}"), 0.0);
    assert_eq!(metric(&page, "parl_leases"), 1.0);
    assert_eq!(metric(&page, "parl_robots_connected"), 1.0);
    // In: the robot's JSON, then the operator's image set; out: one download.
    let received = metric(&page, "parl_transfer_bytes_total{direction=\"in\"}");
    let set_bytes = image_set(frames).len();
    assert!(
        received >= (metrics_json.len() + set_bytes) as f64,
        "{received} bytes in"
    );
    assert_eq!(
        metric(&page, "parl_transfer_bytes_total{direction=\"out\"}"),
        metrics_json.len() as f64
    );
    assert_eq!(
        metric(&page, "parl_upload_errors_total{code=\"InvalidArgument\"}"),
        1.0
    );
    server.stop().await;
}

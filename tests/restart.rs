//! The server binary killed with SIGKILL and restarted on the same database:
//! committed artifacts and round state are intact, an unfinished upload is
//! resumable, and SQLite reports no corruption.

mod common;

use std::time::Duration;

use common::*;
use futures::StreamExt;
use parl_client::Connection;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};

#[tokio::test]
async fn sigkill_after_a_committed_upload_loses_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("parl.db");
    let (mut child, url) = spawn_server(&db, "127.0.0.1:0");

    let anonymous = parl_client::Connection::connect(&url, None)
        .await
        .expect("connect");
    let registered = anonymous
        .register(ENROLLMENT_KEY, "survivor")
        .await
        .expect("register");
    let token = registered.token;
    let robot = anonymous.with_token(&token).expect("token");
    let committed = safetensors(&[("w", &[3 * 256, 1024])]);
    let sha = uploaded(&robot, ArtifactKind::EncoderUpdate, 0, &committed).await;

    let admin = parl_client::Connection::connect(&url, Some(ADMIN_TOKEN))
        .await
        .expect("admin");
    let round = admin
        .operator()
        .start_round(pb::StartRoundRequest { config: None })
        .await
        .expect("round")
        .into_inner();
    robot
        .robot()
        .join_round(pb::JoinRoundRequest { round_id: round.id })
        .await
        .expect("join");
    admin
        .operator()
        .advance_round(pb::AdvanceRoundRequest {
            round_id: round.id,
            to: RoundStage::GeneratorTraining as i32,
            reason: String::new(),
        })
        .await
        .expect("advance");

    // An upload in flight: 2 of 4 MiB staged when the server dies.
    let partial = safetensors(&[("p", &[4 * 256, 1024])]);
    let partial_sha = sha256_hex(&partial);
    let status_req = pb::GetUploadStatusRequest {
        sha256: partial_sha.clone(),
        kind: ArtifactKind::StyleHead as i32,
        round_id: 0,
    };
    let first: Vec<_> = upload_messages(ArtifactKind::StyleHead, 0, &partial, 1 << 20)
        .into_iter()
        .take(3)
        .collect();
    let mut client = robot.robot();
    let stalled = tokio::spawn(async move {
        client
            .upload_artifact(futures::stream::iter(first).chain(futures::stream::pending()))
            .await
    });
    for _ in 0..200 {
        let status = upload_status(&robot, &status_req).await;
        if status.committed_offset == 2 << 20 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    child.kill().expect("SIGKILL");
    child.wait().expect("reap");
    stalled.abort();
    drop((robot, admin, anonymous));

    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", db.display()))
        .await
        .expect("db");
    let integrity: String = sqlx::query_scalar("PRAGMA integrity_check")
        .fetch_one(&pool)
        .await
        .expect("check");
    assert_eq!(integrity, "ok");
    pool.close().await;

    let (mut child, url) = spawn_server(&db, "127.0.0.1:0");
    let robot = parl_client::Connection::connect(&url, Some(&token))
        .await
        .expect("reconnect");
    let (info, got) = download(&robot, &sha)
        .await
        .expect("download after restart");
    assert_eq!(info.sha256, sha);
    assert!(
        got == committed,
        "committed artifact changed across SIGKILL"
    );

    let admin = parl_client::Connection::connect(&url, Some(ADMIN_TOKEN))
        .await
        .expect("admin");
    let round = admin
        .operator()
        .get_round(pb::GetRoundRequest { round_id: round.id })
        .await
        .expect("round")
        .into_inner();
    assert_eq!(round.stage, RoundStage::GeneratorTraining as i32);
    assert_eq!(round.participants.len(), 1);

    // The unfinished upload resumes from its committed offset.
    let status = upload_status(&robot, &status_req).await;
    assert_eq!(status.committed_offset, 2 << 20);
    let header = pb::UploadHeader {
        kind: ArtifactKind::StyleHead as i32,
        round_id: 0,
        total_size: partial.len() as u64,
        sha256: partial_sha,
        offset: status.committed_offset,
    };
    let rest = upload_messages_with(header, &partial[2 << 20..], 1 << 20);
    let rest = futures::stream::iter(rest);
    let resumed = ok(robot.robot().upload_artifact(rest), "resumed").await;
    let resumed_sha = resumed.artifact.expect("info").sha256;
    let (_, got) = download(&robot, &resumed_sha)
        .await
        .expect("download resumed");
    assert!(got == partial, "resumed upload differs");
    let status = robot
        .robot()
        .get_upload_status(status_req)
        .await
        .expect("status")
        .into_inner();
    assert!(status.committed);

    child.kill().expect("kill");
    child.wait().expect("reap");
}

async fn upload_status(
    robot: &Connection,
    request: &pb::GetUploadStatusRequest,
) -> pb::GetUploadStatusResponse {
    robot
        .robot()
        .get_upload_status(request.clone())
        .await
        .expect("status")
        .into_inner()
}

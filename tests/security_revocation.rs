//! Security rules of `parl-server` against a real server on loopback (see
//! docs/security.md). Every refused call asserts its status code and that the
//! database did not change (a snapshot of every table, row by row).
//!
//! Token revocation takes effect at once: on calls, open streams, leases, and
//! uploads and downloads in flight.

mod common;
mod security_common;

use std::time::Duration;

use common::*;
use futures::StreamExt;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use security_common::*;
use tonic::Code;

#[tokio::test]
async fn revocation_takes_effect_at_once_on_calls_streams_and_leases() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let (alice_id, _, alice) = server.robot("alice").await;
    let (_, _, bob) = server.robot("bob").await;
    let round = start_round(&admin).await;
    join(&alice, round).await;
    join(&bob, round).await;
    let sha = uploaded(&alice, ArtifactKind::Metrics, round, br#"{"m": 1}"#).await;

    // Alice holds a lease through an open Subscribe stream, and a download.
    let mut work = alice
        .robot()
        .subscribe(pb::SubscribeRequest { round_id: round })
        .await
        .expect("subscribe")
        .into_inner();
    advance_to(&admin, round, &[RoundStage::GeneratorTraining]).await;
    let item = tokio::time::timeout(PATIENCE, work.next())
        .await
        .expect("an item")
        .expect("open")
        .expect("ok");
    assert_eq!(item.client_id, alice_id);

    // Robots cannot revoke; nothing changes.
    let before = Snapshot::take(&server).await;
    let refused = bob
        .operator()
        .revoke_robot(pb::RevokeRobotRequest {
            client_id: alice_id,
            reason: "bob says".into(),
        })
        .await;
    before
        .assert_refused("robot revokes", refused, Code::Unauthenticated)
        .await;
    let unknown = admin
        .operator()
        .revoke_robot(pb::RevokeRobotRequest {
            client_id: 999,
            reason: "?".into(),
        })
        .await;
    before
        .assert_refused("unknown robot", unknown, Code::NotFound)
        .await;

    let revoked = admin
        .operator()
        .revoke_robot(pb::RevokeRobotRequest {
            client_id: alice_id,
            reason: "stolen".into(),
        })
        .await
        .expect("revoke")
        .into_inner();
    assert_eq!((revoked.released_leases, revoked.ended_streams), (1, 1));
    assert_ne!(revoked.robot.expect("robot").revoked_at, 0);

    // The open stream ends with UNAUTHENTICATED.
    let end = tokio::time::timeout(PATIENCE, work.next())
        .await
        .expect("stream ends")
        .expect("a final status")
        .expect_err("revoked");
    assert_eq!(end.code(), Code::Unauthenticated);

    // Her lease is offered again (to her addressee only, so nobody else takes it
    // here), and every call she makes is UNAUTHENTICATED with nothing changed.
    let pool = server.db().await;
    let (state, owner): (String, Option<i64>) =
        sqlx::query_as("SELECT state, lease_owner FROM work_items WHERE id = ?")
            .bind(item.id as i64)
            .fetch_one(&pool)
            .await
            .expect("item");
    pool.close().await;
    assert_eq!((state.as_str(), owner), ("pending", None));
    let before = Snapshot::take(&server).await;
    for (call, code) in every_robot_call(&alice, round, item.id, &sha).await {
        assert_eq!(code, Code::Unauthenticated, "{call} with a revoked token");
    }
    before.assert_unchanged("revoked calls").await;

    // Bob is unaffected; revoking twice is a no-op.
    who_am_i(&bob, "bob still in").await;
    let again = admin
        .operator()
        .revoke_robot(pb::RevokeRobotRequest {
            client_id: alice_id,
            reason: "again".into(),
        })
        .await
        .expect("idempotent")
        .into_inner();
    assert_eq!(again.released_leases, 0);
    let robots = ok(
        admin
            .operator()
            .list_robots(pb::ListRobotsRequest::default()),
        "list",
    )
    .await
    .robots;
    assert!(
        robots
            .iter()
            .any(|r| r.client_id == alice_id && r.revoked_at != 0)
    );
    server.stop().await;
}

#[tokio::test]
async fn revocation_ends_uploads_and_downloads_in_flight() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let (alice_id, _, alice) = server.robot("alice").await;
    // 8 MiB: more than the flow-control windows and buffers hold in flight.
    let big = safetensors(&[("w", &[2 << 20])]);
    let sha = uploaded(&alice, ArtifactKind::EncoderUpdate, 0, &big).await;
    let mut download = alice
        .robot()
        .download_artifact(pb::DownloadRequest {
            sha256: sha,
            offset: 0,
        })
        .await
        .expect("download")
        .into_inner();
    let first = download.next().await.expect("info").expect("ok");
    assert!(matches!(
        first.msg,
        Some(pb::download_response::Msg::Info(_))
    ));

    // An upload that has sent its header and one chunk, then waits.
    let other = safetensors(&[("v", &[1 << 16])]);
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut messages =
        upload_messages(ArtifactKind::EncoderUpdate, 0, &other, 64 << 10).into_iter();
    for _ in 0..2 {
        tx.send(messages.next().expect("message"))
            .await
            .expect("send");
    }
    let uploading = {
        let alice = alice.clone();
        tokio::spawn(async move {
            alice
                .robot()
                .upload_artifact(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
        })
    };
    // Wait until the server has staged the first chunk.
    let pool = server.db().await;
    for _ in 0..400 {
        let staged: i64 = sqlx::query_scalar("SELECT count(*) FROM upload_chunks c JOIN uploads u ON u.id = c.upload_id WHERE u.state = 'staging'")
            .fetch_one(&pool)
            .await
            .expect("count");
        if staged > 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    pool.close().await;

    let revoked = admin
        .operator()
        .revoke_robot(pb::RevokeRobotRequest {
            client_id: alice_id,
            reason: "lost".into(),
        })
        .await
        .expect("revoke")
        .into_inner();
    assert_eq!(revoked.ended_streams, 2);

    let status = tokio::time::timeout(PATIENCE, uploading)
        .await
        .expect("upload ends")
        .expect("join")
        .expect_err("revoked upload");
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    drop(tx);
    let mut received = 0usize;
    let end = loop {
        match tokio::time::timeout(PATIENCE, download.next())
            .await
            .expect("download ends")
        {
            Some(Ok(pb::DownloadResponse {
                msg: Some(pb::download_response::Msg::Chunk(c)),
            })) => received += c.len(),
            Some(Ok(_)) => {}
            Some(Err(status)) => break status,
            None => panic!("download finished after revocation ({received} bytes)"),
        }
    };
    assert_eq!(end.code(), Code::Unauthenticated);
    assert!(received < big.len(), "{received} of {} bytes", big.len());
    // The interrupted upload was never committed.
    assert_eq!(server.count("artifacts").await, 1);
    server.stop().await;
}

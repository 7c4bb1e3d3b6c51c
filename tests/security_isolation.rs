//! Security rules of `parl-server` against a real server on loopback (see
//! docs/security.md). Every refused call asserts its status code and that the
//! database did not change (a snapshot of every table, row by row).
//!
//! Per-robot isolation: admin calls need the admin token; a robot reads only
//! shared artifacts, its own and inputs leased to it, and acts only on its own
//! leases and in rounds it joined, and sees no peer among a round's
//! participants.

mod common;
mod security_common;

use common::*;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use security_common::*;
use tonic::Code;

#[tokio::test]
async fn admin_calls_need_the_admin_token() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let (_, token, robot) = server.robot("robot").await;
    let round = start_round(&admin).await;
    let sha = admin_upload(
        &admin,
        ArtifactKind::SharedEncoder,
        0,
        &safetensors(&[("e", &[4])]),
    )
    .await;
    let before = Snapshot::take(&server).await;
    let tokens: [Option<&str>; 4] = [None, Some(&token), Some(ENROLLMENT_KEY), Some("wrong")];
    for token in tokens {
        let conn = match token {
            Some(token) => robot.with_token(token).expect("token"),
            None => server.connect(None).await,
        };
        for (call, code) in every_admin_call(&conn, round, &sha).await {
            assert_eq!(code, Code::Unauthenticated, "Admin.{call} with {token:?}");
        }
    }
    before.assert_unchanged("refused admin calls").await;
    // The same calls with the admin token are not refused for authentication.
    for (call, code) in every_admin_call(&admin, round, &sha).await {
        assert_ne!(
            code,
            Code::Unauthenticated,
            "Admin.{call} with the admin token"
        );
    }
    server.stop().await;
}

#[tokio::test]
async fn a_robot_reads_only_shared_artifacts_its_own_and_inputs_leased_to_it() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let (_, _, alice) = server.robot("alice").await;
    let (_, _, bob) = server.robot("bob").await;
    let (round, set) = labelling_round(&server, &[&alice, &bob], 2).await;

    let own = uploaded(
        &alice,
        ArtifactKind::StyleHead,
        0,
        &safetensors(&[("h", &[8])]),
    )
    .await;
    let shared = admin_upload(
        &admin,
        ArtifactKind::SharedEncoder,
        0,
        &safetensors(&[("e", &[8])]),
    )
    .await;
    let cloud_private = admin_upload(
        &admin,
        ArtifactKind::WhereWhat,
        0,
        &safetensors(&[("w", &[8])]),
    )
    .await;
    let labels_json =
        admin_upload(&admin, ArtifactKind::LabelSet, round, br#"{"labels": []}"#).await;

    // Own upload and shared kinds: readable.
    download(&alice, &own).await.expect("own");
    download(&bob, &shared).await.expect("shared");
    // Another robot's upload, cloud-private kinds, an unleased input: refused.
    let before = Snapshot::take(&server).await;
    for (what, reader, sha) in [
        ("another robot's upload", &bob, &own),
        ("cloud WHERE_WHAT", &alice, &cloud_private),
        ("cloud LABEL_SET", &alice, &labels_json),
        ("image set not leased", &alice, &set),
    ] {
        let result = download(reader, sha).await;
        before
            .assert_refused(what, result, Code::PermissionDenied)
            .await;
        let result = reader
            .robot()
            .get_artifact(pb::GetArtifactRequest {
                sha256: sha.clone(),
            })
            .await;
        before
            .assert_refused(what, result, Code::PermissionDenied)
            .await;
    }
    let listed = bob
        .robot()
        .list_artifacts(pb::ListArtifactsRequest::default())
        .await
        .expect("list")
        .into_inner()
        .artifacts;
    assert!(
        listed.is_empty(),
        "bob lists only his own uploads: {listed:?}"
    );

    // Leased to alice: readable by her only, and only while she holds it.
    let task = poll(&alice, round).await.expect("task");
    download(&alice, &set).await.expect("leased input");
    let before = Snapshot::take(&server).await;
    let result = download(&bob, &set).await;
    before
        .assert_refused("input leased to another", result, Code::PermissionDenied)
        .await;
    alice
        .robot()
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: vec![
                pb::Label {
                    frame_index: 0,
                    torque: 0.2,
                },
                pb::Label {
                    frame_index: 1,
                    torque: 0.3,
                },
            ],
        })
        .await
        .expect("labels");
    let before = Snapshot::take(&server).await;
    let result = download(&alice, &set).await;
    before
        .assert_refused("input after the lease", result, Code::PermissionDenied)
        .await;
    server.stop().await;
}

#[tokio::test]
async fn a_robot_acts_only_on_its_own_leases() {
    let server = TestServer::start().await;
    let (_, _, alice) = server.robot("alice").await;
    let (_, _, bob) = server.robot("bob").await;
    let (round, _) = labelling_round(&server, &[&alice, &bob], 2).await;
    let task = poll(&alice, round).await.expect("alice's task");
    let bobs = uploaded(&bob, ArtifactKind::Metrics, round, br#"{"b": 1}"#).await;

    let before = Snapshot::take(&server).await;
    let mut b = bob.robot();
    let labels = vec![
        pb::Label {
            frame_index: 0,
            torque: 0.9,
        },
        pb::Label {
            frame_index: 1,
            torque: 0.9,
        },
    ];
    let result = b
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: labels.clone(),
        })
        .await;
    before
        .assert_refused(
            "labels on another's lease",
            result,
            Code::FailedPrecondition,
        )
        .await;
    let result = b
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: vec![bobs.clone()],
            result_json: String::new(),
        })
        .await;
    before
        .assert_refused("complete another's lease", result, Code::FailedPrecondition)
        .await;
    let result = b
        .fail_work(pb::FailWorkRequest {
            work_id: task.id,
            reason: "mine now".into(),
            permanent: true,
        })
        .await;
    before
        .assert_refused("fail another's lease", result, Code::FailedPrecondition)
        .await;
    let result = b
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: 10_000,
            labels: labels.clone(),
        })
        .await;
    before
        .assert_refused("unknown work item", result, Code::NotFound)
        .await;
    // Alice cannot pass bob's upload off as her output.
    let result = alice
        .robot()
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: vec![bobs],
            result_json: String::new(),
        })
        .await;
    before
        .assert_refused("another's upload as output", result, Code::InvalidArgument)
        .await;
    // Nor her own upload outside the round (id 0), which was checked against
    // no round's tensors.
    let unrounded = uploaded(&alice, ArtifactKind::Metrics, 0, br#"{"a": 1}"#).await;
    let before = Snapshot::take(&server).await;
    let result = alice
        .robot()
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: vec![unrounded],
            result_json: String::new(),
        })
        .await;
    before
        .assert_refused(
            "an upload outside the round as output",
            result,
            Code::InvalidArgument,
        )
        .await;
    server.stop().await;
}

#[tokio::test]
async fn a_robot_cannot_act_in_a_round_it_did_not_join() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let (_, _, member) = server.robot("member").await;
    let (_, _, outsider) = server.robot("outsider").await;
    let round = start_round(&admin).await;
    join(&member, round).await;
    advance_to(&admin, round, &[RoundStage::GeneratorTraining]).await;
    let open_round = start_round(&admin).await;

    let before = Snapshot::take(&server).await;
    let mut o = outsider.robot();
    let result = o.subscribe(pb::SubscribeRequest { round_id: round }).await;
    before
        .assert_refused("Subscribe", result, Code::PermissionDenied)
        .await;
    let result = o.poll_work(pb::PollWorkRequest { round_id: round }).await;
    before
        .assert_refused("PollWork", result, Code::PermissionDenied)
        .await;
    let result = o.get_round(pb::GetRoundRequest { round_id: round }).await;
    before
        .assert_refused("GetRound", result, Code::PermissionDenied)
        .await;
    let result = o.join_round(pb::JoinRoundRequest { round_id: round }).await;
    before
        .assert_refused("JoinRound past OPEN", result, Code::FailedPrecondition)
        .await;
    let result = upload(&outsider, ArtifactKind::Metrics, round, br#"{"x": 1}"#).await;
    before
        .assert_refused("UploadArtifact", result, Code::PermissionDenied)
        .await;
    let result = o
        .get_upload_status(pb::GetUploadStatusRequest {
            sha256: sha256_hex(b"x"),
            kind: ArtifactKind::Metrics as i32,
            round_id: round,
        })
        .await;
    before
        .assert_refused("GetUploadStatus", result, Code::PermissionDenied)
        .await;
    for round_id in [9_999u64, u64::MAX] {
        let result = o.poll_work(pb::PollWorkRequest { round_id }).await;
        let code = if round_id == u64::MAX {
            Code::InvalidArgument
        } else {
            Code::NotFound
        };
        before
            .assert_refused("PollWork unknown round", result, code)
            .await;
    }
    // The member's item was never offered to the outsider (any round).
    assert!(poll(&outsider, 0).await.is_none());
    before.assert_unchanged("an outsider's calls").await;

    // An OPEN round is readable (to decide to join), and the member reads its own.
    o.get_round(pb::GetRoundRequest {
        round_id: open_round,
    })
    .await
    .expect("open round");
    member
        .robot()
        .get_round(pb::GetRoundRequest { round_id: round })
        .await
        .expect("joined round");
    assert!(poll(&member, round).await.is_some());
    server.stop().await;
}

#[tokio::test]
async fn a_robot_sees_no_peer_among_a_rounds_participants() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let round = start_round(&admin).await;
    let (me, _, robot) = server.robot("robot").await;
    let (peer, _, other) = server.robot("peer").await;
    join(&other, round).await;
    let joined = robot
        .robot()
        .join_round(pb::JoinRoundRequest { round_id: round })
        .await
        .expect("join")
        .into_inner()
        .round
        .expect("round");
    assert_eq!(joined.participants, vec![me]);
    let seen = robot
        .robot()
        .get_round(pb::GetRoundRequest { round_id: round })
        .await
        .expect("get round")
        .into_inner();
    assert_eq!(seen.participants, vec![me]);
    let operator = admin
        .operator()
        .get_round(pb::GetRoundRequest { round_id: round })
        .await
        .expect("operator get round")
        .into_inner();
    let mut all = operator.participants;
    all.sort_unstable();
    assert_eq!(all, vec![me.min(peer), me.max(peer)]);
    server.stop().await;
}

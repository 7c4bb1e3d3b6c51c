//! What the security suites share (`security_*.rs`): database snapshots
//! that prove a refused call changed nothing, a round in LABELLING, and
//! every robot and admin call made once.

#![allow(dead_code)]

use std::time::Duration;

use super::common::*;
use parl_client::Connection;
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage};
use tonic::Code;

/// Safety bound on waiting for a stream message (never an assertion on time).
pub const PATIENCE: Duration = Duration::from_secs(20);

// ---------------------------------------------------------------- helpers

/// Every row of every table, as text, taken before calls that must not
/// change the database: equal snapshots mean nothing changed.
pub struct Snapshot<'a> {
    server: &'a TestServer,
    rows: Vec<String>,
}

impl<'a> Snapshot<'a> {
    pub async fn take(server: &'a TestServer) -> Self {
        Self {
            server,
            rows: rows_of_every_table(server).await,
        }
    }

    /// Asserts the database is still as it was.
    pub async fn assert_unchanged(&self, what: &str) {
        assert_eq!(
            rows_of_every_table(self.server).await,
            self.rows,
            "{what} changed the database"
        );
    }

    /// Asserts a call was refused with `code` and left the database as it was.
    pub async fn assert_refused<T: std::fmt::Debug>(
        &self,
        what: &str,
        result: Result<T, tonic::Status>,
        code: Code,
    ) {
        let status = result.expect_err(what);
        assert_eq!(status.code(), code, "{what}: {status:?}");
        self.assert_unchanged(what).await;
    }

    /// As [`Snapshot::assert_refused`], the status's message containing
    /// `says`.
    pub async fn assert_refused_saying<T: std::fmt::Debug>(
        &self,
        what: &str,
        result: Result<T, tonic::Status>,
        code: Code,
        says: &str,
    ) {
        let message = result.as_ref().err().map(|s| s.message().to_owned());
        self.assert_refused(what, result, code).await;
        assert!(
            message.as_deref().is_some_and(|m| m.contains(says)),
            "{what}: {message:?} does not say {says:?}"
        );
    }
}

pub async fn rows_of_every_table(server: &TestServer) -> Vec<String> {
    let pool = server.db().await;
    let mut rows = Vec::new();
    for table in table_names(&pool).await {
        let columns: Vec<String> =
            sqlx::query_scalar(&format!("SELECT name FROM pragma_table_info('{table}')"))
                .fetch_all(&pool)
                .await
                .expect("columns");
        let row = columns
            .iter()
            .map(|c| format!("quote(\"{c}\")"))
            .collect::<Vec<_>>()
            .join(" || '|' || ");
        let values: Vec<String> =
            sqlx::query_scalar(&format!("SELECT {row} FROM \"{table}\" ORDER BY rowid"))
                .fetch_all(&pool)
                .await
                .expect("rows");
        rows.extend(values.into_iter().map(|v| format!("{table}: {v}")));
    }
    pool.close().await;
    rows
}

/// A round in LABELLING with `robots` joined and one LABEL task of `frames`
/// frames over a cloud image set; returns (round, image set sha).
pub async fn labelling_round(
    server: &TestServer,
    robots: &[&Connection],
    frames: usize,
) -> (u64, String) {
    labelling_round_with(server, robots, frames, pb::RoundConfig::default()).await
}

/// [`labelling_round`] with the round's `config`.
pub async fn labelling_round_with(
    server: &TestServer,
    robots: &[&Connection],
    frames: usize,
    config: pb::RoundConfig,
) -> (u64, String) {
    let admin = server.admin().await;
    let round = start_round_with(&admin, config).await.id;
    for robot in robots {
        join(robot, round).await;
    }
    advance_to(&admin, round, &TO_LABELLING).await;
    let set = admin_upload(
        &admin,
        ArtifactKind::GeneratedImageSet,
        round,
        &image_set(frames),
    )
    .await;
    admin
        .operator()
        .create_work_item(pb::CreateWorkItemRequest {
            round_id: round,
            kind: pb::WorkKind::Label as i32,
            inputs: vec![set.clone()],
            params_json: format!(r#"{{"frames": {frames}}}"#),
            ..Default::default()
        })
        .await
        .expect("task");
    (round, set)
}

pub async fn poll(robot: &Connection, round_id: u64) -> Option<pb::WorkItem> {
    ok(
        robot.robot().poll_work(pb::PollWorkRequest { round_id }),
        "poll",
    )
    .await
    .item
}

/// The code a call was answered with: OK for any answer.
pub async fn code_of<T>(call: impl std::future::Future<Output = Result<T, tonic::Status>>) -> Code {
    call.await.map_or_else(|status| status.code(), |_| Code::Ok)
}

/// Calls every `Parl` RPC that needs a token and returns each one's code.
pub async fn every_robot_call(
    conn: &Connection,
    round_id: u64,
    work_id: u64,
    sha: &str,
) -> Vec<(&'static str, Code)> {
    let mut c = conn.robot();
    let sha = sha.to_owned();
    vec![
        ("WhoAmI", code_of(c.who_am_i(pb::WhoAmIRequest {})).await),
        (
            "JoinRound",
            code_of(c.join_round(pb::JoinRoundRequest { round_id })).await,
        ),
        (
            "GetRound",
            code_of(c.get_round(pb::GetRoundRequest { round_id })).await,
        ),
        (
            "Subscribe",
            code_of(c.subscribe(pb::SubscribeRequest { round_id })).await,
        ),
        (
            "PollWork",
            code_of(c.poll_work(pb::PollWorkRequest { round_id })).await,
        ),
        (
            "CompleteWork",
            code_of(c.complete_work(pb::CompleteWorkRequest {
                work_id,
                ..Default::default()
            }))
            .await,
        ),
        (
            "FailWork",
            code_of(c.fail_work(pb::FailWorkRequest {
                work_id,
                reason: "x".into(),
                permanent: false,
            }))
            .await,
        ),
        (
            "SubmitLabels",
            code_of(c.submit_labels(pb::SubmitLabelsRequest {
                work_id,
                labels: vec![pb::Label {
                    frame_index: 0,
                    torque: 0.5,
                }],
            }))
            .await,
        ),
        (
            "UploadArtifact",
            code_of(upload(
                conn,
                ArtifactKind::Metrics,
                round_id,
                br#"{"a": 1}"#,
            ))
            .await,
        ),
        (
            "GetUploadStatus",
            code_of(c.get_upload_status(pb::GetUploadStatusRequest {
                sha256: sha.clone(),
                kind: ArtifactKind::Metrics as i32,
                round_id,
            }))
            .await,
        ),
        (
            "DownloadArtifact",
            code_of(c.download_artifact(pb::DownloadRequest {
                sha256: sha.clone(),
                offset: 0,
            }))
            .await,
        ),
        (
            "GetArtifact",
            code_of(c.get_artifact(pb::GetArtifactRequest {
                sha256: sha.clone(),
            }))
            .await,
        ),
        (
            "ListArtifacts",
            code_of(c.list_artifacts(pb::ListArtifactsRequest::default())).await,
        ),
    ]
}

/// Calls every `Admin` RPC and returns each one's code.
pub async fn every_admin_call(
    conn: &Connection,
    round_id: u64,
    sha: &str,
) -> Vec<(&'static str, Code)> {
    let mut a = conn.operator();
    vec![
        (
            "StartRound",
            code_of(a.start_round(pb::StartRoundRequest { config: None })).await,
        ),
        (
            "GetRound",
            code_of(a.get_round(pb::GetRoundRequest { round_id })).await,
        ),
        (
            "ListRounds",
            code_of(a.list_rounds(pb::ListRoundsRequest::default())).await,
        ),
        (
            "AdvanceRound",
            code_of(a.advance_round(pb::AdvanceRoundRequest {
                round_id,
                to: RoundStage::Failed as i32,
                reason: "x".into(),
            }))
            .await,
        ),
        (
            "CreateWorkItem",
            code_of(a.create_work_item(pb::CreateWorkItemRequest {
                round_id,
                kind: pb::WorkKind::Label as i32,
                inputs: vec![sha.to_owned()],
                params_json: r#"{"frames": 1}"#.into(),
                ..Default::default()
            }))
            .await,
        ),
        (
            "ListWorkItems",
            code_of(a.list_work_items(pb::ListWorkItemsRequest {
                round_id,
                ..Default::default()
            }))
            .await,
        ),
        (
            "ListRobots",
            code_of(a.list_robots(pb::ListRobotsRequest::default())).await,
        ),
        (
            "UploadArtifact",
            code_of(a.upload_artifact(futures::stream::iter(upload_messages(
                ArtifactKind::LabelSet,
                0,
                br#"{"x": 1}"#,
                1024,
            ))))
            .await,
        ),
        (
            "DownloadArtifact",
            code_of(a.download_artifact(pb::DownloadRequest {
                sha256: sha.to_owned(),
                offset: 0,
            }))
            .await,
        ),
        (
            "ListArtifacts",
            code_of(a.list_artifacts(pb::ListArtifactsRequest::default())).await,
        ),
        (
            "RevokeRobot",
            code_of(a.revoke_robot(pb::RevokeRobotRequest {
                client_id: 1,
                reason: "x".into(),
            }))
            .await,
        ),
        (
            "CreateEnrollmentKey",
            code_of(a.create_enrollment_key(pb::CreateEnrollmentKeyRequest::default())).await,
        ),
        (
            "ListEnrollmentKeys",
            code_of(a.list_enrollment_keys(pb::ListEnrollmentKeysRequest::default())).await,
        ),
        (
            "RevokeEnrollmentKey",
            code_of(a.revoke_enrollment_key(pb::RevokeEnrollmentKeyRequest { id: 1 })).await,
        ),
    ]
}

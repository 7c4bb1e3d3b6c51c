//! The server deletes abandoned staged uploads at start: a robot's partial
//! upload survives a restart under the default age limit, and is gone (rows,
//! chunks and `GetUploadStatus`) after a restart with the limit at 0.

use std::path::Path;

use parl_client::Connection;
use parl_proto::v1::{self as pb, ArtifactKind, UploadHeader};
use parl_server::Config;
use parl_test_support::{LoopbackServer, ServerKeys, upload_messages_with};
use sha2::{Digest, Sha256};

const KEY: &str = "gc-enrollment-key";

/// A server over `db` whose staged uploads older than `max_age_s` are
/// deleted at start.
async fn start(db: &Path, max_age_s: u64) -> LoopbackServer {
    let keys = ServerKeys {
        enrollment_key: KEY,
        admin_token: "gc-admin-token",
    };
    LoopbackServer::start(Config {
        staged_upload_max_age_s: max_age_s,
        ..keys.config(db, 2)
    })
    .await
}

async fn staged_status(conn: &Connection, sha256: &str) -> pb::GetUploadStatusResponse {
    conn.robot()
        .get_upload_status(pb::GetUploadStatusRequest {
            sha256: sha256.to_owned(),
            kind: ArtifactKind::Metrics as i32,
            round_id: 0,
        })
        .await
        .expect("status")
        .into_inner()
}

async fn rows(db: &Path, table: &str) -> i64 {
    let pool = sqlx::SqlitePool::connect(&format!("sqlite:{}", db.display()))
        .await
        .expect("db");
    let n = sqlx::query_scalar(&format!("SELECT count(*) FROM {table}"))
        .fetch_one(&pool)
        .await
        .expect("count");
    pool.close().await;
    n
}

#[tokio::test]
async fn restart_with_max_age_zero_deletes_an_abandoned_partial_upload() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("parl.db");
    let content = format!("{{\"loss\": [{}]}}", vec!["0.5"; 400_000].join(","));
    let bytes = content.as_bytes();
    let sha256 = hex::encode(Sha256::digest(bytes));

    // A robot sends the header and the first 1 MiB chunk, then its stream ends.
    let server = start(&db, 24 * 60 * 60).await;
    let anonymous = Connection::connect(&server.url, None)
        .await
        .expect("connect");
    let token = anonymous
        .register(KEY, "gc-robot")
        .await
        .expect("register")
        .token;
    let conn = anonymous.with_token(&token).expect("token");
    // The header and the first 1 MiB chunk only.
    let header = UploadHeader {
        kind: ArtifactKind::Metrics as i32,
        round_id: 0,
        total_size: bytes.len() as u64,
        sha256: sha256.clone(),
        offset: 0,
    };
    let messages = upload_messages_with(header, &bytes[..1 << 20], 1 << 20);
    let refused = conn
        .robot()
        .upload_artifact(futures::stream::iter(messages))
        .await
        .expect_err("an early end is refused");
    assert_eq!(refused.code(), tonic::Code::InvalidArgument, "{refused:?}");
    assert_eq!(
        staged_status(&conn, &sha256).await.committed_offset,
        1 << 20
    );
    server.stop().await;

    // Restarted under the default limit the upload is still resumable.
    let server = start(&db, 24 * 60 * 60).await;
    let conn = Connection::connect(&server.url, Some(&token))
        .await
        .expect("connect");
    assert_eq!(
        staged_status(&conn, &sha256).await.committed_offset,
        1 << 20
    );
    server.stop().await;
    assert_eq!(rows(&db, "upload_chunks").await, 1);

    // Restarted with the limit at 0, the pass at start deletes it.
    let server = start(&db, 0).await;
    let conn = Connection::connect(&server.url, Some(&token))
        .await
        .expect("connect");
    let status = staged_status(&conn, &sha256).await;
    assert_eq!(
        (status.committed_offset, status.total_size, status.committed),
        (0, 0, false)
    );
    server.stop().await;
    assert_eq!(rows(&db, "uploads").await, 0);
    assert_eq!(rows(&db, "upload_chunks").await, 0);
}

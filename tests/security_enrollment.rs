//! Security rules of `parl-server` against a real server on loopback (see
//! docs/security.md). Every refused call asserts its status code and that the
//! database did not change (a snapshot of every table, row by row).
//!
//! Limited enrollment keys admit exactly their uses and nothing after.

mod common;
mod security_common;

use common::*;
use parl_client::Connection;
use parl_proto::v1 as pb;
use security_common::*;
use tonic::Code;

async fn register_with(
    server: &TestServer,
    key: &str,
    name: &str,
) -> Result<pb::RegisterResponse, tonic::Status> {
    server.connect(None).await.register(key, name).await
}

async fn create_key(admin: &Connection, max_uses: u32) -> (u64, String) {
    let created = admin
        .operator()
        .create_enrollment_key(pb::CreateEnrollmentKeyRequest {
            max_uses,
            ttl_seconds: 0,
            label: format!("{max_uses}-use"),
        })
        .await
        .expect("create key")
        .into_inner();
    (created.info.expect("info").id, created.key)
}

#[tokio::test]
async fn enrollment_keys_admit_exactly_their_uses_and_nothing_after() {
    let server = TestServer::start().await;
    let admin = server.admin().await;

    // Single-use (max_uses 0 means 1).
    let (single_id, single) = create_key(&admin, 0).await;
    assert_eq!(single.len(), 64);
    let first = register_with(&server, &single, "one")
        .await
        .expect("first use");
    let before = Snapshot::take(&server).await;
    let second = register_with(&server, &single, "two").await;
    before
        .assert_refused("second use", second, Code::Unauthenticated)
        .await;

    // N-use: 8 concurrent registrations with a 3-use key admit exactly 3.
    let (multi_id, multi) = create_key(&admin, 3).await;
    let attempts = futures::future::join_all((0..8).map(|i| {
        let server = &server;
        let key = multi.clone();
        async move { register_with(server, &key, &format!("fleet-{i}")).await }
    }))
    .await;
    let admitted = attempts.iter().filter(|r| r.is_ok()).count();
    assert_eq!(admitted, 3);
    assert!(
        attempts
            .iter()
            .filter_map(|r| r.as_ref().err())
            .all(|s| s.code() == Code::Unauthenticated)
    );

    // A bad name does not consume a use.
    let (name_id, name_key) = create_key(&admin, 1).await;
    let before = Snapshot::take(&server).await;
    let bad_name = register_with(&server, &name_key, "   ").await;
    before
        .assert_refused("empty name", bad_name, Code::InvalidArgument)
        .await;
    register_with(&server, &name_key, "named")
        .await
        .expect("the use is still there");

    // Revoked, expired and unknown keys admit nobody.
    let (revoked_id, revoked_key) = create_key(&admin, 5).await;
    admin
        .operator()
        .revoke_enrollment_key(pb::RevokeEnrollmentKeyRequest { id: revoked_id })
        .await
        .expect("revoke key");
    let (expired_id, expired_key) = create_key(&admin, 5).await;
    let pool = server.db().await;
    sqlx::query("UPDATE enrollment_keys SET expires_at = 1 WHERE id = ?")
        .bind(expired_id as i64)
        .execute(&pool)
        .await
        .expect("expire");
    pool.close().await;
    let before = Snapshot::take(&server).await;
    let unknown_key = "ab".repeat(32);
    for (what, key) in [
        ("revoked key", revoked_key.as_str()),
        ("expired key", expired_key.as_str()),
        ("unknown key", unknown_key.as_str()),
        ("empty key", ""),
    ] {
        let result = register_with(&server, key, "late").await;
        before
            .assert_refused(what, result, Code::Unauthenticated)
            .await;
    }
    let unknown = admin
        .operator()
        .revoke_enrollment_key(pb::RevokeEnrollmentKeyRequest { id: 999 })
        .await;
    before
        .assert_refused("revoke unknown key", unknown, Code::NotFound)
        .await;

    // The static key still works, and the records say who came in how.
    register_with(&server, ENROLLMENT_KEY, "static")
        .await
        .expect("static key");
    let request = pb::ListEnrollmentKeysRequest::default();
    let keys = ok(admin.operator().list_enrollment_keys(request), "list keys")
        .await
        .keys;
    let uses = |id: u64| {
        keys.iter()
            .find(|k| k.id == id)
            .map(|k| (k.uses, k.max_uses))
    };
    assert_eq!(uses(single_id), Some((1, 1)));
    assert_eq!(uses(multi_id), Some((3, 3)));
    assert_eq!(uses(name_id), Some((1, 1)));
    assert_eq!(uses(revoked_id), Some((0, 5)));
    assert!(keys.iter().any(|k| k.id == revoked_id && k.revoked_at != 0));
    let robots = ok(
        admin
            .operator()
            .list_robots(pb::ListRobotsRequest::default()),
        "robots",
    )
    .await
    .robots;
    assert_eq!(robots.len(), 1 + 3 + 1 + 1);
    let by_key = |id: u64| robots.iter().filter(|r| r.enrollment_key_id == id).count();
    assert_eq!((by_key(single_id), by_key(multi_id), by_key(0)), (1, 3, 1));
    assert!(robots.iter().any(|r| r.client_id == first.client_id));

    // Out-of-range requests are refused and create nothing.
    let before = Snapshot::take(&server).await;
    for request in [
        pb::CreateEnrollmentKeyRequest {
            max_uses: 2_000_000,
            ..Default::default()
        },
        pb::CreateEnrollmentKeyRequest {
            ttl_seconds: u64::MAX,
            ..Default::default()
        },
        pb::CreateEnrollmentKeyRequest {
            label: "x".repeat(200),
            ..Default::default()
        },
    ] {
        let result = admin.operator().create_enrollment_key(request).await;
        before
            .assert_refused("bad key request", result, Code::InvalidArgument)
            .await;
    }
    server.stop().await;
}

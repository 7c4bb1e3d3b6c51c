//! Security rules of `parl-server` against a real server on loopback: TLS,
//! token revocation, limited enrollment keys, per-robot isolation and the
//! per-peer limits. Every refused call asserts its status code and that the
//! database did not change (a snapshot of every table, row by row).

mod common;

use std::time::Duration;

use common::*;
use futures::StreamExt;
use parl_client::{Connection, ConnectionError, Tls};
use parl_proto::v1::{self as pb, ArtifactKind, RoundStage, UploadHeader};
use tonic::Code;

/// Safety bound on waiting for a stream message (never an assertion on time).
const PATIENCE: Duration = Duration::from_secs(20);

// ---------------------------------------------------------------- helpers

/// Every row of every table, as text, taken before calls that must not
/// change the database: equal snapshots mean nothing changed.
struct Snapshot<'a> {
    server: &'a TestServer,
    rows: Vec<String>,
}

impl<'a> Snapshot<'a> {
    async fn take(server: &'a TestServer) -> Self {
        Self {
            server,
            rows: rows_of_every_table(server).await,
        }
    }

    /// Asserts the database is still as it was.
    async fn assert_unchanged(&self, what: &str) {
        assert_eq!(
            rows_of_every_table(self.server).await,
            self.rows,
            "{what} changed the database"
        );
    }

    /// Asserts a call was refused with `code` and left the database as it was.
    async fn assert_refused<T: std::fmt::Debug>(
        &self,
        what: &str,
        result: Result<T, tonic::Status>,
        code: Code,
    ) {
        let status = result.expect_err(what);
        assert_eq!(status.code(), code, "{what}: {status:?}");
        self.assert_unchanged(what).await;
    }
}

async fn rows_of_every_table(server: &TestServer) -> Vec<String> {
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
async fn labelling_round(
    server: &TestServer,
    robots: &[&Connection],
    frames: usize,
) -> (u64, String) {
    let admin = server.admin().await;
    let round = start_round(&admin).await;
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

async fn poll(robot: &Connection, round_id: u64) -> Option<pb::WorkItem> {
    robot
        .robot()
        .poll_work(pb::PollWorkRequest { round_id })
        .await
        .expect("poll")
        .into_inner()
        .item
}

/// The code a call was answered with: OK for any answer.
async fn code_of<T>(call: impl std::future::Future<Output = Result<T, tonic::Status>>) -> Code {
    call.await.map_or_else(|status| status.code(), |_| Code::Ok)
}

/// Calls every `Parl` RPC that needs a token and returns each one's code.
async fn every_robot_call(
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
async fn every_admin_call(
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
            code_of(a.list_rounds(pb::ListRoundsRequest {})).await,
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
            code_of(a.list_work_items(pb::ListWorkItemsRequest { round_id })).await,
        ),
        (
            "ListRobots",
            code_of(a.list_robots(pb::ListRobotsRequest {})).await,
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
            code_of(a.list_enrollment_keys(pb::ListEnrollmentKeysRequest {})).await,
        ),
        (
            "RevokeEnrollmentKey",
            code_of(a.revoke_enrollment_key(pb::RevokeEnrollmentKeyRequest { id: 1 })).await,
        ),
    ]
}

// ---------------------------------------------------------------- TLS

/// A private CA and a server certificate it signed for localhost/127.0.0.1.
struct Pki {
    ca_pem: String,
    cert_pem: String,
    key_pem: String,
}

fn pki() -> Pki {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair,
        KeyUsagePurpose,
    };
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).expect("ca params");
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "PARL test fleet CA");
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let ca =
        CertifiedIssuer::self_signed(ca_params, KeyPair::generate().expect("ca key")).expect("ca");
    let key = KeyPair::generate().expect("server key");
    let cert = CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()])
        .expect("server params")
        .signed_by(&key, &ca)
        .expect("server cert");
    Pki {
        ca_pem: ca.pem(),
        cert_pem: cert.pem(),
        key_pem: key.serialize_pem(),
    }
}

/// A TLS server with `pki`'s certificate; returns it and its https URL.
async fn tls_server(pki: &Pki, dir: &std::path::Path) -> (TestServer, String) {
    let cert = dir.join("server.pem");
    let key = dir.join("server.key");
    std::fs::write(&cert, &pki.cert_pem).expect("cert");
    std::fs::write(&key, &pki.key_pem).expect("key");
    let server = TestServer::start_with(|config| {
        config.tls_cert = Some(cert);
        config.tls_key = Some(key);
    })
    .await;
    let url = format!("https://127.0.0.1:{}", server.addr.port());
    (server, url)
}

async fn register_at(url: &str, tls: Option<&Tls>) -> Result<pb::RegisterResponse, String> {
    let conn = Connection::connect_with(url, None, tls)
        .await
        .map_err(|e| format!("connect: {e}"))?;
    conn.register(ENROLLMENT_KEY, "tls-robot")
        .await
        .map_err(|s| format!("register: {s:?}"))
}

#[tokio::test]
async fn tls_round_trip_works_with_the_fleet_ca_and_nothing_else_gets_through() {
    let dir = tempfile::tempdir().expect("tempdir");
    let pki = pki();
    let (server, url) = tls_server(&pki, dir.path()).await;
    let ca = Tls::from_ca_pem(pki.ca_pem.clone());

    // With the CA: register, upload, download.
    let registered = register_at(&url, Some(&ca)).await.expect("tls register");
    let robot = Connection::connect_with(&url, Some(&registered.token), Some(&ca))
        .await
        .expect("tls connect");
    let bytes = br#"{"loss": 0.25}"#;
    let sha = upload(&robot, ArtifactKind::Metrics, 0, bytes)
        .await
        .expect("tls upload")
        .artifact
        .expect("info")
        .sha256;
    let (_, got) = download(&robot, &sha).await.expect("tls download");
    assert_eq!(got, bytes);
    let before = Snapshot::take(&server).await;

    // Without the CA (public roots only), with another CA, and in plaintext:
    // no call gets through and nothing is stored.
    register_at(&url, None).await.expect_err("no CA");
    let stranger = Tls::from_ca_pem(self::pki().ca_pem);
    register_at(&url, Some(&stranger))
        .await
        .expect_err("wrong CA");
    let plaintext = format!("http://127.0.0.1:{}", server.addr.port());
    register_at(&plaintext, None)
        .await
        .expect_err("plaintext client to a TLS server");
    before.assert_unchanged("calls without the fleet CA").await;

    // A CA with an http:// URL is refused locally, not silently ignored.
    assert!(matches!(
        Connection::connect_with(&plaintext, None, Some(&ca)).await,
        Err(ConnectionError::CaForPlaintext { .. })
    ));

    // Failed handshakes did not hurt the server.
    let me = robot
        .robot()
        .who_am_i(pb::WhoAmIRequest {})
        .await
        .expect("still serving")
        .into_inner();
    assert_eq!(me.client_id, registered.client_id);
    server.stop().await;
}

#[tokio::test]
async fn plaintext_on_a_network_address_is_refused_before_the_database_is_touched() {
    let dir = tempfile::tempdir().expect("tempdir");
    let db = dir.path().join("parl.db");
    let config = parl_server::Config {
        db: db.clone(),
        enrollment_key: ENROLLMENT_KEY.into(),
        admin_token: ADMIN_TOKEN.into(),
        ..parl_server::Config::default()
    };
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0")
        .await
        .expect("bind");
    let error = parl_server::serve_on(listener, config, std::future::pending())
        .await
        .expect_err("refused");
    assert!(
        matches!(
            error,
            parl_server::ServeError::Tls(parl_server::tls::TlsError::PlaintextRefused(_))
        ),
        "{error}"
    );
    assert!(error.to_string().contains("--allow-plaintext"), "{error}");
    assert!(!db.exists(), "no database may be created");
}

// ---------------------------------------------------------------- revocation

#[tokio::test]
async fn revocation_takes_effect_at_once_on_calls_streams_and_leases() {
    let server = TestServer::start().await;
    let admin = server.admin().await;
    let (alice_id, _, alice) = server.robot("alice").await;
    let (_, _, bob) = server.robot("bob").await;
    let round = start_round(&admin).await;
    join(&alice, round).await;
    join(&bob, round).await;
    let sha = upload(&alice, ArtifactKind::Metrics, round, br#"{"m": 1}"#)
        .await
        .expect("upload")
        .artifact
        .expect("info")
        .sha256;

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
    bob.robot()
        .who_am_i(pb::WhoAmIRequest {})
        .await
        .expect("bob still in");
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
    let robots = admin
        .operator()
        .list_robots(pb::ListRobotsRequest {})
        .await
        .expect("list")
        .into_inner()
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
    let sha = upload(&alice, ArtifactKind::EncoderUpdate, 0, &big)
        .await
        .expect("upload")
        .artifact
        .expect("info")
        .sha256;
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

// ---------------------------------------------------------------- enrollment keys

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
    let keys = admin
        .operator()
        .list_enrollment_keys(pb::ListEnrollmentKeysRequest {})
        .await
        .expect("list keys")
        .into_inner()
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
    let robots = admin
        .operator()
        .list_robots(pb::ListRobotsRequest {})
        .await
        .expect("robots")
        .into_inner()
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

// ---------------------------------------------------------------- isolation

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

    let own = upload(
        &alice,
        ArtifactKind::StyleHead,
        0,
        &safetensors(&[("h", &[8])]),
    )
    .await
    .expect("upload")
    .artifact
    .expect("info")
    .sha256;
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
    let bobs = upload(&bob, ArtifactKind::Metrics, round, br#"{"b": 1}"#)
        .await
        .expect("bob uploads")
        .artifact
        .expect("info")
        .sha256;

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

// ---------------------------------------------------------------- limits

#[tokio::test]
async fn a_million_chunk_upload_stops_at_the_chunk_limit_and_stores_nothing() {
    let server = TestServer::start().await;
    let (_, _, robot) = server.robot("chatty").await;
    let header = UploadHeader {
        kind: ArtifactKind::Metrics as i32,
        round_id: 0,
        total_size: 1 << 20,
        sha256: sha256_hex(b"whatever"),
        offset: 0,
    };
    // 10^6 empty chunks, generated lazily.
    let messages = futures::stream::iter(
        std::iter::once(pb::UploadRequest {
            msg: Some(pb::upload_request::Msg::Header(header)),
        })
        .chain((0..1_000_000).map(|_| pb::UploadRequest {
            msg: Some(pb::upload_request::Msg::Chunk(Default::default())),
        })),
    );
    let status = robot
        .robot()
        .upload_artifact(messages)
        .await
        .expect_err("refused");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("65536"), "{status:?}");
    server.assert_nothing_stored().await;
    server.stop().await;

    // With a small limit, 1-byte chunks: the staged bytes are deleted.
    let server = TestServer::start_with(|c| c.limits.max_chunks_per_upload = 16).await;
    let (_, _, robot) = server.robot("chatty").await;
    let bytes = format!(r#"{{"padding": "{}"}}"#, "x".repeat(40));
    let status = robot
        .robot()
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::Metrics,
            0,
            bytes.as_bytes(),
            1,
        )))
        .await
        .expect_err("refused");
    assert_eq!(status.code(), Code::ResourceExhausted, "{status:?}");
    server.assert_nothing_stored().await;
    upload(&robot, ArtifactKind::Metrics, 0, bytes.as_bytes())
        .await
        .expect("the same content in one chunk");
    server.stop().await;
}

#[tokio::test]
async fn open_streams_per_robot_are_limited() {
    let server = TestServer::start_with(|c| c.limits.max_streams_per_robot = 2).await;
    let (_, _, robot) = server.robot("greedy").await;
    let (_, _, other) = server.robot("modest").await;
    let sha = upload(&robot, ArtifactKind::Metrics, 0, br#"{"a": 1}"#)
        .await
        .expect("upload")
        .artifact
        .expect("info")
        .sha256;
    let mut r = robot.robot();
    let first = r
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("1st");
    let _second = r
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("2nd");
    let before = Snapshot::take(&server).await;
    let result = r.subscribe(pb::SubscribeRequest { round_id: 0 }).await;
    before
        .assert_refused("3rd Subscribe", result, Code::ResourceExhausted)
        .await;
    let result = download(&robot, &sha).await;
    before
        .assert_refused("download past the limit", result, Code::ResourceExhausted)
        .await;
    let result = upload(&robot, ArtifactKind::Metrics, 0, br#"{"b": 2}"#).await;
    before
        .assert_refused("upload past the limit", result, Code::ResourceExhausted)
        .await;
    // Another robot is not affected.
    other
        .robot()
        .subscribe(pb::SubscribeRequest { round_id: 0 })
        .await
        .expect("another robot");
    // Closing a stream frees its slot (the server notices the reset).
    drop(first);
    let mut freed = false;
    for _ in 0..400 {
        if r.subscribe(pb::SubscribeRequest { round_id: 0 })
            .await
            .is_ok()
        {
            freed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    assert!(freed, "a closed stream's slot was never freed");
    server.stop().await;
}

#[tokio::test]
async fn a_stalled_transfer_gives_its_slot_to_waiting_robots() {
    // One transfer each way at a time, and 200 ms without progress frees a slot.
    let server = TestServer::start_with(|c| {
        c.limits.active_transfers = 1;
        c.limits.transfer_idle_ms = 200;
    })
    .await;
    let (_, _, stalled) = server.robot("stalled").await;
    let (_, _, other) = server.robot("other").await;
    let bytes = safetensors(&[("w", &[4 * 256, 1024])]); // 4 MiB
    let sha = upload(&other, ArtifactKind::EncoderUpdate, 0, &bytes)
        .await
        .expect("upload")
        .artifact
        .expect("info")
        .sha256;
    // The same content, stored once, is the stalled robot's own too.
    upload(&stalled, ArtifactKind::EncoderUpdate, 0, &bytes)
        .await
        .expect("upload");
    let patience = Duration::from_secs(20);

    // A robot opens a download and stops reading after the first message...
    let mut stuck = stalled
        .robot()
        .download_artifact(pb::DownloadRequest {
            sha256: sha.clone(),
            offset: 0,
        })
        .await
        .expect("open download")
        .into_inner();
    let first = stuck.next().await.expect("a message");
    // ...and another robot's download still completes.
    let (_, got) = tokio::time::timeout(patience, download(&other, &sha))
        .await
        .expect("a stalled download held the only slot")
        .expect("download");
    assert!(got == bytes, "downloaded bytes differ");

    // A robot sends an upload's header and first chunk, then nothing...
    let slow = safetensors(&[("w", &[2 * 256, 1024])]);
    let mut messages = upload_messages(ArtifactKind::EncoderUpdate, 0, &slow, 1 << 20).into_iter();
    let (feed, fed) = tokio::sync::mpsc::channel(8);
    for message in messages.by_ref().take(2) {
        feed.send(message).await.expect("queue");
    }
    let mut slow_robot = stalled.robot();
    let slow_upload = tokio::spawn(async move {
        slow_robot
            .upload_artifact(tokio_stream::wrappers::ReceiverStream::new(fed))
            .await
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    // ...and another robot's upload still completes.
    let other_bytes = safetensors(&[("w", &[256, 1024]), ("b", &[8])]);
    tokio::time::timeout(
        patience,
        upload(&other, ArtifactKind::EncoderUpdate, 0, &other_bytes),
    )
    .await
    .expect("a stalled upload held the only slot")
    .expect("upload");

    // Both stalled transfers finish once their robot moves again.
    for message in messages {
        feed.send(message).await.expect("queue");
    }
    drop(feed);
    let response = tokio::time::timeout(patience, slow_upload)
        .await
        .expect("the resumed upload finishes")
        .expect("task")
        .expect("upload")
        .into_inner();
    assert_eq!(response.artifact.expect("info").size, slow.len() as u64);
    let mut rest = Vec::new();
    for message in std::iter::once(first).chain(
        tokio::time::timeout(patience, stuck.collect::<Vec<_>>())
            .await
            .expect("the resumed download finishes"),
    ) {
        if let Some(pb::download_response::Msg::Chunk(c)) = message.expect("no error").msg {
            rest.extend_from_slice(&c);
        }
    }
    assert!(rest == bytes, "the resumed download's bytes differ");
    server.stop().await;
}

#[tokio::test]
async fn labels_per_request_free_text_and_outputs_are_limited() {
    let server = TestServer::start_with(|c| {
        c.limits.max_labels_per_request = 2;
        c.limits.max_text_bytes = 1024;
        c.limits.max_outputs_per_completion = 4;
    })
    .await;
    let (_, _, robot) = server.robot("labeller").await;
    let (round, _) = labelling_round(&server, &[&robot], 3).await;
    let task = poll(&robot, round).await.expect("task");
    let label = |frame_index| pb::Label {
        frame_index,
        torque: 0.5,
    };
    let mut c = robot.robot();
    let before = Snapshot::take(&server).await;
    let result = c
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: vec![label(0), label(1), label(2)],
        })
        .await;
    before
        .assert_refused("3 labels, limit 2", result, Code::ResourceExhausted)
        .await;
    let result = c
        .fail_work(pb::FailWorkRequest {
            work_id: task.id,
            reason: "r".repeat(1025),
            permanent: false,
        })
        .await;
    before
        .assert_refused("long reason", result, Code::InvalidArgument)
        .await;
    let result = c
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: Vec::new(),
            result_json: format!(r#"{{"x": "{}"}}"#, "y".repeat(1024)),
        })
        .await;
    before
        .assert_refused("long result_json", result, Code::InvalidArgument)
        .await;
    let result = c
        .complete_work(pb::CompleteWorkRequest {
            work_id: task.id,
            outputs: vec![sha256_hex(b"o"); 5],
            result_json: String::new(),
        })
        .await;
    before
        .assert_refused("5 outputs, limit 4", result, Code::InvalidArgument)
        .await;
    let accepted = c
        .submit_labels(pb::SubmitLabelsRequest {
            work_id: task.id,
            labels: vec![label(0), label(2)],
        })
        .await
        .expect("within the limit")
        .into_inner()
        .accepted;
    assert_eq!(accepted, 2);
    server.stop().await;
}

#[tokio::test]
async fn oversized_messages_are_refused_before_they_are_buffered() {
    let server = TestServer::start().await;
    let (_, token, _) = server.robot("big").await;
    // A raw client without the client library's own size limit.
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone())
        .expect("url")
        .connect()
        .await
        .expect("connect");
    let bearer: tonic::metadata::MetadataValue<tonic::metadata::Ascii> =
        format!("Bearer {token}").parse().expect("ascii");
    let mut raw = pb::parl_client::ParlClient::with_interceptor(
        channel,
        move |mut r: tonic::Request<()>| -> Result<tonic::Request<()>, tonic::Status> {
            r.metadata_mut().insert("authorization", bearer.clone());
            Ok(r)
        },
    );
    let before = Snapshot::take(&server).await;

    // A unary message over the limit: tonic refuses it unread.
    let labels = vec![
        pb::Label {
            frame_index: 1,
            torque: 0.5
        };
        200_000
    ];
    let result = raw
        .submit_labels(pb::SubmitLabelsRequest { work_id: 1, labels })
        .await;
    before
        .assert_refused("2 MB unary message", result, Code::OutOfRange)
        .await;

    // An upload chunk message over the limit: the upload is refused.
    let bytes = vec![b' '; 3 << 20];
    let result = raw
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::Metrics,
            0,
            &bytes,
            2 << 20,
        )))
        .await;
    before
        .assert_refused("2 MiB chunk message", result, Code::ResourceExhausted)
        .await;
    // A chunk within the message limit but over 1 MiB: INVALID_ARGUMENT.
    let result = raw
        .upload_artifact(futures::stream::iter(upload_messages(
            ArtifactKind::Metrics,
            0,
            &bytes,
            (1 << 20) + 1,
        )))
        .await;
    before
        .assert_refused("1 MiB + 1 chunk", result, Code::InvalidArgument)
        .await;

    // Metadata past the header-list limit never reaches a handler.
    let mut request = tonic::Request::new(pb::WhoAmIRequest {});
    request
        .metadata_mut()
        .insert("x-padding", "p".repeat(64 << 10).parse().expect("ascii"));
    raw.who_am_i(request).await.expect_err("oversized metadata");
    before.assert_unchanged("oversized messages").await;
    // And the server still serves.
    server
        .connect(Some(&token))
        .await
        .robot()
        .who_am_i(pb::WhoAmIRequest {})
        .await
        .expect("still serving");
    server.stop().await;
}

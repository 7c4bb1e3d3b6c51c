//! Security rules of `parl-server` against a real server on loopback (see
//! docs/security.md). Every refused call asserts its status code and that the
//! database did not change (a snapshot of every table, row by row).
//!
//! TLS: the fleet CA admits the server, nothing else does, and plaintext on a
//! network address is refused before the database is touched.

mod common;
mod security_common;

use common::*;
use parl_client::{Connection, ConnectionError, Tls};
use parl_proto::v1::{self as pb, ArtifactKind};
use security_common::*;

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
    let sha = uploaded(&robot, ArtifactKind::Metrics, 0, bytes).await;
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
    let me = who_am_i(&robot, "still serving").await;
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

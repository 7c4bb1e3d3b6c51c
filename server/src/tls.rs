//! Transport security: TLS (rustls, via tonic) from PEM files, and the rule
//! that plaintext is served only on loopback unless the operator asks for it.
//!
//! Bearer tokens and enrollment keys travel in request metadata, so a
//! plaintext listener on a network hands them to anyone on the path. The
//! server therefore refuses to start one without `allow_plaintext`; loopback
//! stays plaintext-friendly for tests, the demo and local tools.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::transport::{Identity, ServerTlsConfig};

use crate::config::Config;

/// Why the transport cannot be set up as configured.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file could not be read.
    #[error("reading {what} {path}: {source}")]
    Read {
        /// `tls_cert` or `tls_key`.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A PEM file holds no PEM block of the expected kind.
    #[error("{what} {path} holds no PEM {expected} block")]
    NotPem {
        /// `tls_cert` or `tls_key`.
        what: &'static str,
        /// The file.
        path: PathBuf,
        /// What was looked for.
        expected: &'static str,
    },
    /// Plaintext on a non-loopback address without `allow_plaintext`.
    #[error(
        "refusing to serve plaintext on non-loopback {0}: give --tls-cert and --tls-key, \
         or --allow-plaintext if the network is trusted"
    )]
    PlaintextRefused(SocketAddr),
}

/// The TLS config to serve with: `None` for plaintext, which is allowed on
/// loopback addresses or when `config.allow_plaintext` is set.
pub fn server_tls(config: &Config, local: SocketAddr) -> Result<Option<ServerTlsConfig>, TlsError> {
    let (Some(cert), Some(key)) = (&config.tls_cert, &config.tls_key) else {
        if !local.ip().is_loopback() && !config.allow_plaintext {
            return Err(TlsError::PlaintextRefused(local));
        }
        return Ok(None);
    };
    let cert_pem = read_pem(cert, "tls_cert", "CERTIFICATE")?;
    let key_pem = read_pem(key, "tls_key", "PRIVATE KEY")?;
    Ok(Some(
        ServerTlsConfig::new()
            .identity(Identity::from_pem(cert_pem, key_pem))
            .timeout(Duration::from_millis(
                config.limits.tls_handshake_timeout_ms,
            )),
    ))
}

/// Reads a PEM file and checks it has a block whose label ends with
/// `expected` (`CERTIFICATE`; `PRIVATE KEY` also matches `RSA PRIVATE KEY`
/// and `EC PRIVATE KEY`), so a swapped or empty file is named clearly instead
/// of failing inside the TLS handshake.
fn read_pem(path: &Path, what: &'static str, expected: &'static str) -> Result<Vec<u8>, TlsError> {
    let bytes = std::fs::read(path).map_err(|source| TlsError::Read {
        what,
        path: path.to_owned(),
        source,
    })?;
    let text = String::from_utf8_lossy(&bytes);
    let has_block = text.lines().any(|line| {
        line.strip_prefix("-----BEGIN ")
            .and_then(|rest| rest.strip_suffix("-----"))
            .is_some_and(|label| label.ends_with(expected))
    });
    if !has_block {
        return Err(TlsError::NotPem {
            what,
            path: path.to_owned(),
            expected,
        });
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn addr(s: &str) -> SocketAddr {
        s.parse().expect("addr")
    }

    #[test]
    fn plaintext_only_on_loopback_unless_allowed() {
        let mut config = Config::default();
        assert!(matches!(server_tls(&config, addr("127.0.0.1:1")), Ok(None)));
        assert!(matches!(server_tls(&config, addr("[::1]:1")), Ok(None)));
        assert!(matches!(
            server_tls(&config, addr("0.0.0.0:1")),
            Err(TlsError::PlaintextRefused(_))
        ));
        config.allow_plaintext = true;
        assert!(matches!(server_tls(&config, addr("0.0.0.0:1")), Ok(None)));
    }

    #[test]
    fn missing_or_swapped_pem_files_are_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cert = dir.path().join("cert.pem");
        let key = dir.path().join("key.pem");
        std::fs::write(
            &cert,
            "-----BEGIN PRIVATE KEY-----\nAA==\n-----END PRIVATE KEY-----\n",
        )
        .expect("write");
        let config = Config {
            tls_cert: Some(cert.clone()),
            tls_key: Some(key.clone()),
            ..Config::default()
        };
        let error = server_tls(&config, addr("127.0.0.1:1")).expect_err("not a cert");
        assert!(
            matches!(
                error,
                TlsError::NotPem {
                    what: "tls_cert",
                    ..
                }
            ),
            "{error}"
        );
        std::fs::write(
            &cert,
            "-----BEGIN CERTIFICATE-----\nAA==\n-----END CERTIFICATE-----\n",
        )
        .expect("write");
        let error = server_tls(&config, addr("127.0.0.1:1")).expect_err("no key file");
        assert!(
            matches!(
                error,
                TlsError::Read {
                    what: "tls_key",
                    ..
                }
            ),
            "{error}"
        );
    }
}

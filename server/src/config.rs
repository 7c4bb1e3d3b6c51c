//! Server settings: defaults, then a TOML file, then environment variables,
//! then command-line flags (later wins).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::domain::Durability;
use crate::validate::{ClassIds, ModelSpecs};

/// Everything `serve` needs.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Address to listen on (`127.0.0.1:50051`); port 0 picks a free port,
    /// which the server logs and prints on stdout.
    pub listen: SocketAddr,
    /// Where to serve Prometheus metrics over plain HTTP (`GET /metrics`);
    /// none by default. The page holds counts and durations only, no
    /// names, tokens or artifacts.
    pub metrics_listen: Option<SocketAddr>,
    /// SQLite database file, created if missing (`parl.db`).
    pub db: PathBuf,
    /// Shared secret robots present to `Register`. Required, non-empty.
    pub enrollment_key: String,
    /// Bearer token of the `Admin` service. Required, non-empty.
    pub admin_token: String,
    /// Per-kind upload size caps, bytes.
    pub size_caps: SizeCaps,
    /// Class ids a semantic map may hold (default 0..=19 and 255 = ignore).
    pub class_ids: ClassIds,
    /// Required tensors per safetensors artifact kind; kinds not listed only
    /// get the structural safetensors check. Filled from `parl-dat`'s model
    /// presets by whoever builds the config (see `ModelSpecs`).
    pub model_specs: ModelSpecs,
    /// Read connections to SQLite (8); writes go through one connection.
    pub read_connections: u32,
    /// A staged upload no chunk has reached for this long, seconds, is
    /// abandoned: it is deleted with its chunks (86400 = one day; 0 deletes
    /// every staged upload not in progress at each pass). A robot resumes a
    /// broken upload within seconds, so a day only catches the dead ones.
    pub staged_upload_max_age_s: u64,
    /// Seconds between passes over staged uploads (600); one pass also runs
    /// at start, before the server listens.
    pub staged_upload_gc_interval_s: u64,
    /// PEM certificate chain to serve TLS with (with `tls_key`).
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `tls_cert`.
    pub tls_key: Option<PathBuf>,
    /// Serve plaintext on a non-loopback address. Without TLS the server
    /// refuses to listen anywhere but loopback unless this is set, so
    /// bearer tokens never cross a network in clear by accident.
    pub allow_plaintext: bool,
    /// Bounds on what one peer may ask of the server.
    pub limits: Limits,
    /// Run the cloud's side of every round (the coordinator: initial
    /// encoder, FedAvg, augmentation, labelling farm, assisted policy) —
    /// true by default. Off, an operator drives each stage through the Admin
    /// service (AdvanceRound, CreateWorkItem, artifact uploads), as tests of
    /// the robot side and external cloud pipelines do.
    pub cloud_steps: bool,
    /// Largest size of the database file, bytes (0, the default: whatever
    /// the disk holds). A write past it is refused as if the disk were full:
    /// the caller gets RESOURCE_EXHAUSTED, the server logs it, nothing
    /// partial is kept (docs/faults.md).
    pub max_db_bytes: u64,
    /// Open the database read-only (inspecting a copy or a backup, a volume
    /// mounted read-only): reads are served, every write answers UNAVAILABLE
    /// "database is read-only", and neither the round coordinator nor the
    /// staged-upload collector runs. The database must exist and be migrated.
    pub read_only: bool,
    /// What an acknowledged write survives (`normal`, the default: a crash
    /// of the server process; `full`: a power loss too, at an fsync per
    /// commit; docs/faults.md, "Durability").
    pub durability: Durability,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 50051)),
            metrics_listen: None,
            db: PathBuf::from("parl.db"),
            enrollment_key: String::new(),
            admin_token: String::new(),
            size_caps: SizeCaps::default(),
            class_ids: ClassIds::default(),
            model_specs: ModelSpecs::default(),
            read_connections: 8,
            staged_upload_max_age_s: 24 * 60 * 60,
            staged_upload_gc_interval_s: 600,
            tls_cert: None,
            tls_key: None,
            allow_plaintext: false,
            cloud_steps: true,
            limits: Limits::default(),
            max_db_bytes: 0,
            read_only: false,
            durability: Durability::default(),
        }
    }
}

/// Bounds on what a peer controls, each refused with a clear status when
/// exceeded (see docs/security.md).
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Messages (header and chunks, empty ones included) one upload stream
    /// may carry (65,536: a 2 GiB bundle in 32 KiB chunks); past it the
    /// upload is RESOURCE_EXHAUSTED and its staged bytes deleted.
    pub max_chunks_per_upload: u64,
    /// Streams (Subscribe, uploads, downloads) one robot may hold open at
    /// once (16); one more is RESOURCE_EXHAUSTED.
    pub max_streams_per_robot: usize,
    /// Labels one `SubmitLabels` may carry (10,000); more is
    /// RESOURCE_EXHAUSTED.
    pub max_labels_per_request: usize,
    /// `Register` calls one peer address may make a minute (600: a burst of
    /// 600, then one every 0.1 s); more are RESOURCE_EXHAUSTED. 0: no limit.
    pub register_per_minute: u32,
    /// Frames one uploaded map bundle or image set may index (10,000); more
    /// is INVALID_ARGUMENT before any frame is decoded. With the round's
    /// frame size, also checked then, it bounds what one bundle makes the
    /// cloud decode.
    pub max_bundle_frames: usize,
    /// Concurrent HTTP/2 streams (calls) per connection (64).
    pub max_concurrent_streams_per_connection: u32,
    /// Bytes of a `result_json`, failure `reason` or other free text a robot
    /// sends to be stored (64 KiB); more is INVALID_ARGUMENT.
    pub max_text_bytes: usize,
    /// Outputs one `CompleteWork` may name (1,024); more is INVALID_ARGUMENT.
    pub max_outputs_per_completion: usize,
    /// Uploads, and separately downloads, moving bytes at once, server-wide
    /// (8: they keep two cores busy); more wait their turn, holding only
    /// their flow-control window, so the server's memory does not grow with
    /// the number of robots.
    pub active_transfers: usize,
    /// Milliseconds a transfer may make no progress before its slot goes to
    /// a waiting one (2,000); it queues again when it moves.
    pub transfer_idle_ms: u64,
    /// Bytes one robot may hold in one round (round 0, outside rounds,
    /// counts as one): its artifacts' content and its staged uploads'
    /// declared sizes (8 GiB; 0: no quota). An upload past it is
    /// RESOURCE_EXHAUSTED before anything is staged. A robot acts only in
    /// rounds it joined, so this bounds what it can store.
    pub robot_round_quota_bytes: u64,
    /// Of `active_transfers`, the slots one robot may hold at once in each
    /// direction (2): a robot's further transfers wait behind its own, so a
    /// robot, however many streams it opens, leaves the rest to others.
    pub transfer_slots_per_robot: usize,
    /// Bytes per second a transfer must move while it holds a slot,
    /// averaged over `transfer_rate_window_ms` (16,384; 0: no minimum). A
    /// slower one is ended ABORTED, an upload's staged bytes kept for a
    /// resume: a robot trickling a byte at a time cannot sit on a slot.
    pub min_transfer_bytes_per_s: u64,
    /// Milliseconds over which that rate is judged (10,000).
    pub transfer_rate_window_ms: u64,
    /// Milliseconds a unary call may take before it is answered
    /// DEADLINE_EXCEEDED (60,000; a client's shorter `grpc-timeout` wins).
    /// Client-streaming uploads are bounded by their transfer rate instead,
    /// streaming answers by their peer.
    pub request_timeout_ms: u64,
    /// Milliseconds between HTTP/2 pings on an idle connection (30,000; 0:
    /// none). A peer that does not answer one within `keepalive_timeout_ms`
    /// is disconnected, and its streams end: a half-open link gives back
    /// what its calls held.
    pub keepalive_interval_ms: u64,
    /// Milliseconds to wait for a ping's answer (10,000).
    pub keepalive_timeout_ms: u64,
    /// TCP connections served at once (1,024); further peers wait in the
    /// listen backlog until one closes.
    pub max_connections: usize,
    /// Milliseconds a TLS handshake may take (10,000); a peer that stalls
    /// in it is disconnected.
    pub tls_handshake_timeout_ms: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_chunks_per_upload: 65_536,
            max_streams_per_robot: 16,
            max_labels_per_request: 10_000,
            register_per_minute: 600,
            max_bundle_frames: 10_000,
            max_concurrent_streams_per_connection: 64,
            max_text_bytes: 64 << 10,
            max_outputs_per_completion: 1024,
            active_transfers: 8,
            transfer_idle_ms: 2000,
            robot_round_quota_bytes: 8 << 30,
            transfer_slots_per_robot: 2,
            min_transfer_bytes_per_s: 16 << 10,
            transfer_rate_window_ms: 10_000,
            request_timeout_ms: 60_000,
            keepalive_interval_ms: 30_000,
            keepalive_timeout_ms: 10_000,
            max_connections: 1024,
            tls_handshake_timeout_ms: 10_000,
        }
    }
}

/// Upload size caps in bytes, by class of kind. Past its cap an upload is
/// RESOURCE_EXHAUSTED.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SizeCaps {
    /// Safetensors kinds: encoder, head, discriminator, policies (1 GiB).
    pub model: u64,
    /// Map bundles and image sets (2 GiB).
    pub bundle: u64,
    /// JSON kinds: metrics, dataset stats, label sets (16 MiB).
    pub json: u64,
    /// Overrides by kind name (e.g. `metrics = 1024`), as in
    /// `ArtifactKind::as_str_name` without the `ARTIFACT_KIND_` prefix,
    /// lowercase.
    pub by_kind: BTreeMap<String, u64>,
}

impl Default for SizeCaps {
    fn default() -> Self {
        Self {
            model: 1 << 30,
            bundle: 2 << 30,
            json: 16 << 20,
            by_kind: BTreeMap::new(),
        }
    }
}

/// Command-line flags of `serve` (also read from `PARL_*` environment
/// variables); each overrides the TOML file.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ServeArgs {
    /// TOML config file (fields as in `Config`).
    #[arg(long, env = "PARL_CONFIG")]
    pub config: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, env = "PARL_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Serve Prometheus metrics at `http://ADDR/metrics`.
    #[arg(long, env = "PARL_METRICS_LISTEN", value_name = "ADDR")]
    pub metrics_listen: Option<SocketAddr>,
    /// SQLite database file.
    #[arg(long, env = "PARL_DB")]
    pub db: Option<PathBuf>,
    /// Enrollment key robots register with.
    #[arg(long, env = "PARL_ENROLLMENT_KEY", hide_env_values = true)]
    pub enrollment_key: Option<String>,
    /// Admin bearer token.
    #[arg(long, env = "PARL_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<String>,
    /// Age in seconds past which an unfinished staged upload is deleted.
    #[arg(long, env = "PARL_STAGED_UPLOAD_MAX_AGE_S")]
    pub staged_upload_max_age_s: Option<u64>,
    /// Seconds between garbage-collection passes over staged uploads.
    #[arg(long, env = "PARL_STAGED_UPLOAD_GC_INTERVAL_S")]
    pub staged_upload_gc_interval_s: Option<u64>,
    /// PEM certificate chain: serve TLS (needs `--tls-key`).
    #[arg(long, env = "PARL_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long, env = "PARL_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Serve plaintext on a non-loopback address (tokens travel in clear).
    #[arg(long, env = "PARL_ALLOW_PLAINTEXT")]
    pub allow_plaintext: bool,
    /// Largest database size in bytes (0 = no cap).
    #[arg(long, env = "PARL_MAX_DB_BYTES")]
    pub max_db_bytes: Option<u64>,
    /// Open the database read-only: serve reads, refuse writes.
    #[arg(long, env = "PARL_READ_ONLY")]
    pub read_only: bool,
    /// What an acknowledged write survives: `normal` (a server crash) or
    /// `full` (a power loss too, an fsync per commit).
    #[arg(long, env = "PARL_DURABILITY", value_enum)]
    pub durability: Option<Durability>,
}

/// Why a config could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML file could not be read.
    #[error("reading config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML file is malformed.
    #[error("parsing config {path}: {source}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// Why.
        source: toml::de::Error,
    },
    /// A required setting is missing.
    #[error("{0} is required (flag, PARL_* env var or config file)")]
    Missing(&'static str),
    /// A setting has a value the server cannot run with.
    #[error("{setting}: {problem}")]
    Invalid {
        /// The setting.
        setting: &'static str,
        /// What is wrong with its value.
        problem: &'static str,
    },
    /// Settings that do not go together.
    #[error("{0}")]
    Inconsistent(&'static str),
}

impl Config {
    /// Reads a TOML file over the defaults.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        toml::from_str(&text).map_err(|source| ConfigError::Parse {
            path: path.to_owned(),
            source,
        })
    }

    /// Defaults, then `args.config`'s file, then env vars and flags.
    pub fn load(args: &ServeArgs) -> Result<Self, ConfigError> {
        let mut config = match &args.config {
            Some(path) => Self::from_toml_file(path)?,
            None => Self::default(),
        };
        if let Some(listen) = args.listen {
            config.listen = listen;
        }
        if let Some(metrics) = args.metrics_listen {
            config.metrics_listen = Some(metrics);
        }
        if let Some(db) = &args.db {
            config.db = db.clone();
        }
        if let Some(key) = &args.enrollment_key {
            config.enrollment_key = key.clone();
        }
        if let Some(token) = &args.admin_token {
            config.admin_token = token.clone();
        }
        if let Some(age) = args.staged_upload_max_age_s {
            config.staged_upload_max_age_s = age;
        }
        if let Some(interval) = args.staged_upload_gc_interval_s {
            config.staged_upload_gc_interval_s = interval;
        }
        if let Some(cert) = &args.tls_cert {
            config.tls_cert = Some(cert.clone());
        }
        if let Some(key) = &args.tls_key {
            config.tls_key = Some(key.clone());
        }
        config.allow_plaintext |= args.allow_plaintext;
        if let Some(bytes) = args.max_db_bytes {
            config.max_db_bytes = bytes;
        }
        config.read_only |= args.read_only;
        if let Some(durability) = args.durability {
            config.durability = durability;
        }
        config.check()?;
        Ok(config)
    }

    /// Rejects configs the server cannot run with.
    pub fn check(&self) -> Result<(), ConfigError> {
        if self.enrollment_key.is_empty() {
            return Err(ConfigError::Missing("enrollment_key"));
        }
        if self.admin_token.is_empty() {
            return Err(ConfigError::Missing("admin_token"));
        }
        if self.staged_upload_gc_interval_s == 0 {
            return Err(ConfigError::Invalid {
                setting: "staged_upload_gc_interval_s",
                problem: "must be at least 1 second",
            });
        }
        let limits = &self.limits;
        for (setting, value) in [
            ("limits.request_timeout_ms", limits.request_timeout_ms),
            ("limits.keepalive_timeout_ms", limits.keepalive_timeout_ms),
            (
                "limits.tls_handshake_timeout_ms",
                limits.tls_handshake_timeout_ms,
            ),
            ("limits.max_connections", limits.max_connections as u64),
        ] {
            if value == 0 {
                return Err(ConfigError::Invalid {
                    setting,
                    problem: "must be at least 1",
                });
            }
        }
        if self.tls_cert.is_some() != self.tls_key.is_some() {
            return Err(ConfigError::Inconsistent(
                "tls_cert and tls_key go together: give both or neither",
            ));
        }
        if self.admin_token == self.enrollment_key {
            return Err(ConfigError::Inconsistent(
                "admin_token and enrollment_key must differ: every robot knows the enrollment key",
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_file_and_the_file_overrides_defaults() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("parl.toml");
        std::fs::write(
            &path,
            "db = \"from-file.db\"\nenrollment_key = \"file-key\"\nadmin_token = \"file-admin\"\n[size_caps]\njson = 10\n",
        )
        .expect("write");
        let args = ServeArgs {
            config: Some(path),
            enrollment_key: Some("flag-key".into()),
            ..ServeArgs::default()
        };
        let config = Config::load(&args).expect("load");
        assert_eq!(config.db, PathBuf::from("from-file.db"));
        assert_eq!(config.enrollment_key, "flag-key");
        assert_eq!(config.admin_token, "file-admin");
        assert_eq!(config.size_caps.json, 10);
        assert_eq!(config.size_caps.model, 1 << 30);
        assert_eq!(config.staged_upload_max_age_s, 24 * 60 * 60);
    }

    #[test]
    fn durability_is_normal_unless_the_file_or_a_flag_says_full() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("parl.toml");
        let keys = "enrollment_key = \"k\"\nadmin_token = \"a\"\n";
        std::fs::write(&path, keys).expect("write");
        let args = |durability| ServeArgs {
            config: Some(path.clone()),
            durability,
            ..ServeArgs::default()
        };
        assert_eq!(
            Config::load(&args(None)).expect("load").durability,
            Durability::Normal
        );
        assert_eq!(
            Config::load(&args(Some(Durability::Full)))
                .expect("load")
                .durability,
            Durability::Full
        );
        std::fs::write(&path, format!("{keys}durability = \"full\"\n")).expect("write");
        assert_eq!(
            Config::load(&args(None)).expect("load").durability,
            Durability::Full
        );
        std::fs::write(&path, format!("{keys}durability = \"sometimes\"\n")).expect("write");
        let err = Config::load(&args(None)).expect_err("an unknown durability");
        assert!(err.to_string().contains("durability"), "{err}");
    }

    #[test]
    fn staged_upload_gc_settings_come_from_file_and_flags() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("parl.toml");
        std::fs::write(
            &path,
            "enrollment_key = \"k\"\nadmin_token = \"a\"\nstaged_upload_max_age_s = 60\nstaged_upload_gc_interval_s = 5\n",
        )
        .expect("write");
        let from_file = Config::load(&ServeArgs {
            config: Some(path.clone()),
            ..ServeArgs::default()
        })
        .expect("load");
        assert_eq!(from_file.staged_upload_max_age_s, 60);
        assert_eq!(from_file.staged_upload_gc_interval_s, 5);
        let flagged = Config::load(&ServeArgs {
            config: Some(path.clone()),
            staged_upload_max_age_s: Some(0),
            ..ServeArgs::default()
        })
        .expect("load");
        assert_eq!(flagged.staged_upload_max_age_s, 0);
        let never = Config::load(&ServeArgs {
            config: Some(path),
            staged_upload_gc_interval_s: Some(0),
            ..ServeArgs::default()
        });
        assert!(matches!(
            never,
            Err(ConfigError::Invalid {
                setting: "staged_upload_gc_interval_s",
                ..
            })
        ));
    }

    #[test]
    fn tls_settings_come_from_the_file_and_flags_and_go_in_pairs() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("parl.toml");
        std::fs::write(
            &path,
            "enrollment_key = \"k\"\nadmin_token = \"a\"\ntls_cert = \"c.pem\"\n[limits]\nmax_streams_per_robot = 3\n",
        )
        .expect("write");
        let args = ServeArgs {
            config: Some(path.clone()),
            ..ServeArgs::default()
        };
        assert!(matches!(
            Config::load(&args),
            Err(ConfigError::Inconsistent(_))
        ));
        let args = ServeArgs {
            config: Some(path),
            tls_key: Some("k.pem".into()),
            ..ServeArgs::default()
        };
        let config = Config::load(&args).expect("load");
        assert_eq!(config.tls_cert, Some(PathBuf::from("c.pem")));
        assert_eq!(config.tls_key, Some(PathBuf::from("k.pem")));
        assert_eq!(config.limits.max_streams_per_robot, 3);
        assert_eq!(config.limits.max_labels_per_request, 10_000);
        assert!(!config.allow_plaintext);
    }

    #[test]
    fn admin_token_equal_to_the_enrollment_key_is_refused() {
        let args = ServeArgs {
            enrollment_key: Some("same".into()),
            admin_token: Some("same".into()),
            ..ServeArgs::default()
        };
        assert!(matches!(
            Config::load(&args),
            Err(ConfigError::Inconsistent(_))
        ));
    }

    #[test]
    fn missing_secrets_are_refused() {
        assert!(matches!(
            Config::load(&ServeArgs::default()),
            Err(ConfigError::Missing("enrollment_key"))
        ));
    }
}

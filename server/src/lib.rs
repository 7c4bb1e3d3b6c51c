//! PARL cloud server: the `parl.v1` gRPC services over a SQLite artifact
//! store and the persisted round state machine.
//!
//! [`serve`] runs until its shutdown future resolves, then drains and returns;
//! `main.rs` only parses flags and wires SIGINT/SIGTERM.

pub mod api;
pub mod artifacts;
pub mod auth;
pub mod config;
pub mod connection_cap;
pub mod crash_points;
pub mod deadline;
pub mod domain;
pub mod error;
pub mod health;
pub mod metrics;
pub mod peers;
pub mod round;
pub mod sessions;
pub mod state;
pub mod store;
pub mod tls;
pub mod transfer_slots;
pub mod validate;

use std::future::Future;
use std::net::SocketAddr;
use std::time::Duration;

use parl_proto::v1::{admin_server::AdminServer, parl_server::ParlServer};
use tokio::net::TcpListener;
use tokio::sync::watch;

pub use config::{Config, ServeArgs};
pub use error::{Error, Result};
pub use store::{MIGRATOR, Store, StoreOptions};

/// Largest gRPC message: a 1 MiB chunk plus framing. A larger message is
/// refused by tonic before it is buffered (OUT_OF_RANGE).
pub const MAX_MESSAGE_BYTES: usize = parl_proto::MAX_CHUNK_BYTES + 64 * 1024;

/// Largest request header block (metadata) a peer may send, bytes.
const MAX_HEADER_LIST_BYTES: u32 = 16 << 10;

/// Why the server stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The settings are incomplete or inconsistent.
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    /// Could not bind the listen address.
    #[error("binding {addr}: {source}")]
    Bind {
        /// Address.
        addr: SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// Could not open or migrate the database.
    #[error("opening database {path}: {source}")]
    Database {
        /// File.
        path: std::path::PathBuf,
        /// Why.
        source: Error,
    },
    /// TLS is misconfigured, or plaintext was refused on a network address.
    #[error("tls: {0}")]
    Tls(#[from] tls::TlsError),
    /// Reflection descriptors are broken (a build problem).
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    /// The transport failed.
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Binds `config.listen` (and `config.metrics_listen`) and serves until
/// `shutdown` resolves.
pub async fn serve(
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let listener = bind(config.listen).await?;
    serve_on(listener, config, shutdown).await
}

/// The `serve` command of `parl-server` and `parl`: loads the settings,
/// binds, prints the bound addresses on stdout (gRPC first, then the metrics
/// page if any) so that scripts and tests started with port 0 learn the
/// ports, and serves until SIGINT or SIGTERM.
pub async fn serve_command(args: &ServeArgs) -> Result<(), ServeError> {
    let config = Config::load(args)?;
    let listener = bind(config.listen).await?;
    let local = listener.local_addr().map_err(|source| ServeError::Bind {
        addr: config.listen,
        source,
    })?;
    println!("parl-server listening on {local}");
    let metrics = match config.metrics_listen {
        Some(addr) => {
            let metrics = bind(addr).await?;
            let local = metrics
                .local_addr()
                .map_err(|source| ServeError::Bind { addr, source })?;
            println!("parl-server metrics on http://{local}/metrics");
            Some(metrics)
        }
        None => None,
    };
    serve_on_listeners(listener, metrics, config, shutdown_signal()).await
}

async fn bind(addr: SocketAddr) -> Result<TcpListener, ServeError> {
    TcpListener::bind(addr)
        .await
        .map_err(|source| ServeError::Bind { addr, source })
}

/// Serves on an already bound listener (tests bind `127.0.0.1:0` first),
/// binding `config.metrics_listen` when set.
pub async fn serve_on(
    listener: TcpListener,
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let metrics = match config.metrics_listen {
        Some(addr) => Some(bind(addr).await?),
        None => None,
    };
    serve_on_listeners(listener, metrics, config, shutdown).await
}

/// Serves gRPC on `listener` and, when given, the Prometheus page
/// (`GET /metrics`) on `metrics`, whatever `config.metrics_listen` says.
/// Opens and migrates the database, serves `parl.v1.Parl`, `parl.v1.Admin`,
/// `grpc.health.v1.Health` and reflection (v1 and v1alpha), runs the round coordinator
/// ([`round::coordinator`]), and after `shutdown` resolves ends open streams, drains
/// in-flight calls, stops the coordinator and the metrics page and closes the database.
pub async fn serve_on_listeners(
    listener: TcpListener,
    metrics: Option<TcpListener>,
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    let local = listener.local_addr().map_err(|source| ServeError::Bind {
        addr: config.listen,
        source,
    })?;
    // Checked before the database opens: a refused transport changes nothing.
    let tls = tls::server_tls(&config, local)?;
    let limits = config.limits.clone();
    let store = Store::open_with(
        &config.db,
        store::StoreOptions {
            read_connections: config.read_connections,
            max_db_bytes: config.max_db_bytes,
            read_only: config.read_only,
            checkpoints: store::CheckpointPolicy::default(),
            durability: config.durability,
        },
    )
    .await
    .map_err(|source| ServeError::Database {
        path: config.db.clone(),
        source,
    })?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let stop_rx_for_health = stop_rx.clone();
    let read_only = config.read_only;
    let state = state::ServerState::new(store.clone(), config, stop_rx);
    // Abandoned staged uploads: one pass before listening, then periodically
    // (not on a read-only database: there is nothing it could delete).
    let gc = if read_only {
        tracing::warn!("database opened read-only: reads are served, writes answer UNAVAILABLE");
        None
    } else {
        if let Err(error) = artifacts::collect_stale_uploads(
            &state,
            state.config.staged_upload_max_age_s,
            store::now_s(),
        )
        .await
        {
            tracing::warn!(%error, "garbage collection of staged uploads at start failed");
        }
        Some(tokio::spawn(artifacts::run_staged_upload_gc(state.clone())))
    };

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    // The first probe before listening, so the first Check already knows.
    let first = health::check(&health_reporter, &store, read_only, None).await;
    let health_watch = tokio::spawn(health::watch_database(
        health_reporter,
        store.clone(),
        read_only,
        first,
        stop_rx_for_health,
    ));
    let reflection_v1 = reflection_builder().build_v1()?;
    let reflection_v1alpha = reflection_builder().build_v1alpha()?;

    let coordinator =
        (state.config.cloud_steps && !read_only).then(|| round::spawn_coordinator(state.clone()));
    let metrics_page = match metrics {
        Some(metrics) => {
            let addr = metrics.local_addr().map_err(|source| ServeError::Bind {
                addr: local,
                source,
            })?;
            tracing::info!(%addr, "metrics at http://{addr}/metrics");
            let mut stop = state.shutdown.clone();
            Some(tokio::spawn(api::metrics_http::serve(
                metrics,
                state.clone(),
                async move {
                    let _ = stop.wait_for(|stopped| *stopped).await;
                },
            )))
        }
        None => None,
    };
    let parl = ParlServer::new(api::parl::ParlService::new(state.clone()))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let admin = AdminServer::new(api::admin::AdminService::new(state))
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);

    tracing::info!(%local, tls = tls.is_some(), "parl-server listening");
    let signal = async move {
        shutdown.await;
        tracing::info!("shutting down: ending streams, draining calls");
        let _ = stop_tx.send(true);
    };
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls)?;
    }
    let keepalive = (limits.keepalive_interval_ms > 0)
        .then(|| Duration::from_millis(limits.keepalive_interval_ms));
    let served = builder
        // Flow-control windows bound what a client can push ahead of SQLite:
        // a robot whose upload waits for the writer parks up to a window of
        // bytes here; 256 KiB per stream is as fast as larger windows
        // (docs/perf-transfers.md).
        .initial_stream_window_size(Some(256 << 10))
        .initial_connection_window_size(Some(512 << 10))
        .max_concurrent_streams(Some(limits.max_concurrent_streams_per_connection))
        .http2_max_header_list_size(Some(MAX_HEADER_LIST_BYTES))
        .http2_keepalive_interval(keepalive)
        .http2_keepalive_timeout(Some(Duration::from_millis(limits.keepalive_timeout_ms)))
        .layer(deadline::UnaryDeadlineLayer::new(Duration::from_millis(
            limits.request_timeout_ms,
        )))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(parl)
        .add_service(admin)
        // Nagle's algorithm is off on every connection: it holds back the small
        // frames the server answers an upload with (window updates) while earlier
        // ones are unacknowledged, and the robot stops sending until they come
        // (docs/perf-transfers.md).
        .serve_with_incoming_shutdown(
            connection_cap::accept_capped(listener, limits.max_connections),
            signal,
        )
        .await;
    // The shutdown signal (or, on a transport error, the dropped sender)
    // stops the coordinator and the staged-upload collector; their last
    // writes land before the store closes.
    if let Some(Err(error)) = match coordinator {
        Some(task) => Some(task.await),
        None => None,
    } {
        tracing::error!(%error, "round coordinator panicked");
    }
    if let Some(gc) = gc {
        let _ = gc.await;
    }
    let _ = health_watch.await;
    if let Some(page) = metrics_page {
        match page.await {
            Ok(Err(error)) => tracing::warn!(%error, "metrics page failed"),
            Err(error) => tracing::error!(%error, "metrics page panicked"),
            Ok(Ok(())) => {}
        }
    }
    store.close().await;
    served?;
    tracing::info!("parl-server stopped");
    Ok(())
}

/// Reflection over every service this server answers. Both protocol versions
/// are served because clients differ: grpcurl tries v1 then v1alpha, Python's
/// grpcio-reflection only speaks v1alpha. Each version lists both reflection
/// services (tonic-reflection would otherwise add only its own descriptor), so
/// the two answer ListServices alike. The builder is not `Clone`, hence a
/// function called once per version.
fn reflection_builder() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .include_reflection_service(false)
        .register_encoded_file_descriptor_set(parl_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET)
}

/// The server's allocator policy: transfer buffers (1 MiB chunks, allocated
/// and freed on many threads) up to 4 MiB come from at most two arenas, each
/// keeping at most 16 MiB of freed memory at its top, so the RSS stays bounded
/// with the number of concurrent transfers instead of growing with per-thread
/// arenas that never shrink (measurements: docs/perf-transfers.md).
pub const ALLOCATOR_POLICY: parl_dat::allocator::MallocPolicy = parl_dat::allocator::MallocPolicy {
    mmap_threshold: 4 << 20,
    trim_threshold: 16 << 20,
    arena_max: Some(2),
};

/// Applies [`ALLOCATOR_POLICY`] as the process's one allocator policy (call
/// once at process start, before threads exist): the cloud steps' training
/// then runs with it too, instead of replacing it on the first step.
pub fn tune_allocator() {
    parl_dat::allocator::apply(ALLOCATOR_POLICY);
}

/// Logs to stderr (`RUST_LOG` filters, default `info`), as JSON when `json`.
pub fn init_tracing(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Text => builder.try_init(),
    };
}

/// How a binary writes its logs on stderr (`--log-format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line (tracing-subscriber's JSON format), for log
    /// collectors.
    Json,
}

/// Resolves on SIGINT or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut sig) => {
                sig.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
}

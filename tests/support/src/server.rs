//! A server under test: `parl_server::serve_on` in this process with a
//! shutdown signal, or a `serve` binary as a child process.

use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use parl_server::{Config, ServeError};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

/// The enrollment key and admin token a test server is started with.
#[derive(Debug, Clone, Copy)]
pub struct ServerKeys {
    pub enrollment_key: &'static str,
    pub admin_token: &'static str,
}

impl ServerKeys {
    /// A config over `db` with these keys and the tests' read pool of
    /// `read_connections`; the rest defaults.
    pub fn config(&self, db: &Path, read_connections: u32) -> Config {
        Config {
            db: db.to_path_buf(),
            enrollment_key: self.enrollment_key.into(),
            admin_token: self.admin_token.into(),
            read_connections,
            ..Config::default()
        }
    }
}

/// `parl_server::serve_on` on a fresh loopback port, in this process.
#[derive(Debug)]
pub struct LoopbackServer {
    pub addr: SocketAddr,
    /// `http://{addr}`.
    pub url: String,
    /// Where its Prometheus page is, when started with one.
    pub metrics: Option<SocketAddr>,
    stop: Option<oneshot::Sender<()>>,
    task: Option<JoinHandle<Result<(), ServeError>>>,
}

impl LoopbackServer {
    /// Binds `127.0.0.1:0` and serves `config` there until [`Self::stop`].
    pub async fn start(config: Config) -> Self {
        Self::start_serving(config, false).await
    }

    /// As [`Self::start`], with the Prometheus page on another
    /// `127.0.0.1:0` ([`Self::metrics`]).
    pub async fn start_with_metrics(config: Config) -> Self {
        Self::start_serving(config, true).await
    }

    async fn start_serving(config: Config, with_metrics: bool) -> Self {
        let bind = || tokio::net::TcpListener::bind("127.0.0.1:0");
        let listener = bind().await.expect("bind");
        let addr = listener.local_addr().expect("addr");
        let metrics = if with_metrics {
            Some(bind().await.expect("bind metrics"))
        } else {
            None
        };
        let metrics_addr = metrics.as_ref().map(|m| m.local_addr().expect("addr"));
        let (stop, stopped) = oneshot::channel::<()>();
        let task = tokio::spawn(parl_server::serve_on_listeners(
            listener,
            metrics,
            config,
            async {
                let _ = stopped.await;
            },
        ));
        Self {
            addr,
            url: format!("http://{addr}"),
            metrics: metrics_addr,
            stop: Some(stop),
            task: Some(task),
        }
    }

    /// Stops it gracefully and waits; panics when serving had failed.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(task) = self.task.take() {
            task.await.expect("join").expect("serve");
        }
    }
}

/// Starts `binary serve --listen {listen} --db {db}` with `keys` and `extra`
/// flags (stdout piped, stderr inherited, `RUST_LOG=warn`) and reads the
/// address it prints on its first line: the child and `http://{address}`.
pub fn spawn_serve(
    binary: &Path,
    db: &Path,
    listen: &str,
    keys: ServerKeys,
    extra: &[&str],
) -> (Child, String) {
    spawn_serve_with_env(binary, db, listen, keys, extra, &[])
}

/// [`spawn_serve`] with `env` added to the child's environment.
pub fn spawn_serve_with_env(
    binary: &Path,
    db: &Path,
    listen: &str,
    keys: ServerKeys,
    extra: &[&str],
    env: &[(&str, &str)],
) -> (Child, String) {
    let mut child = Command::new(binary)
        .envs(env.iter().copied())
        .args(["serve", "--listen", listen, "--db"])
        .arg(db)
        .args([
            "--enrollment-key",
            keys.enrollment_key,
            "--admin-token",
            keys.admin_token,
        ])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {}: {e}", binary.display()));
    let stdout = child.stdout.take().expect("stdout");
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(stdout), &mut line)
        .expect("read the listening line");
    let addr = line.trim().rsplit(' ').next().expect("address").to_owned();
    assert!(!addr.is_empty(), "{} printed no address", binary.display());
    (child, format!("http://{addr}"))
}

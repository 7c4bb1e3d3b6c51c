//! `grpc.health.v1.Health`: SERVING while the database answers; NOT_SERVING
//! while it fails, and always on a read-only database (reads are served, but
//! no robot can take part in a round), so a load balancer or an orchestrator
//! sends robots elsewhere.

use std::time::Duration;

use tokio::sync::watch;
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use crate::store::Store;

/// How often the database is probed.
pub const PROBE_INTERVAL: Duration = Duration::from_secs(2);

/// The names health answers for: the whole server ("") and both APIs.
pub fn services() -> [&'static str; 3] {
    [
        "",
        parl_proto::v1::parl_server::SERVICE_NAME,
        parl_proto::v1::admin_server::SERVICE_NAME,
    ]
}

/// Sets every service in [`services`] to `status`.
pub async fn report(reporter: &HealthReporter, status: ServingStatus) {
    for service in services() {
        reporter.set_service_status(service, status).await;
    }
}

/// What health says of a probe's outcome.
pub fn status_of(read_only: bool, probe: &crate::Result<()>) -> ServingStatus {
    match (read_only, probe) {
        (false, Ok(())) => ServingStatus::Serving,
        _ => ServingStatus::NotServing,
    }
}

/// Probes the database and reports what it finds, logging a change from
/// `last`; returns the status.
pub async fn check(
    reporter: &HealthReporter,
    store: &Store,
    read_only: bool,
    last: Option<ServingStatus>,
) -> ServingStatus {
    let probe = store.probe().await;
    let status = status_of(read_only, &probe);
    if last != Some(status) {
        match &probe {
            Err(error) => tracing::warn!(%error, "database probe failed: health NOT_SERVING"),
            Ok(()) if read_only => tracing::info!("read-only database: health NOT_SERVING"),
            Ok(()) => tracing::info!("database answers: health SERVING"),
        }
        report(reporter, status).await;
    }
    status
}

/// Checks the database every [`PROBE_INTERVAL`] after the `first` check,
/// until `stop`.
pub async fn watch_database(
    reporter: HealthReporter,
    store: Store,
    read_only: bool,
    first: ServingStatus,
    mut stop: watch::Receiver<bool>,
) {
    let mut last = first;
    loop {
        tokio::select! {
            () = tokio::time::sleep(PROBE_INTERVAL) => {}
            _ = stop.changed() => return,
        }
        if *stop.borrow() {
            return;
        }
        last = check(&reporter, &store, read_only, Some(last)).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn serving_only_while_the_database_answers_and_takes_writes() {
        assert_eq!(status_of(false, &Ok(())), ServingStatus::Serving);
        assert_eq!(status_of(true, &Ok(())), ServingStatus::NotServing);
        let failed = Err(crate::Error::Internal("disk I/O error".into()));
        assert_eq!(status_of(false, &failed), ServingStatus::NotServing);
        assert_eq!(services()[1], "parl.v1.Parl");
        assert_eq!(services()[2], "parl.v1.Admin");
    }
}

//! The server's Prometheus metrics: counters and histograms the handlers and
//! the coordinator add to as things happen, gauges set from the database and
//! the stream registry each time the endpoint is scraped
//! (`api::metrics_http`, `--metrics-listen`).
//!
//! Names follow Prometheus' conventions: a `parl_` prefix, base units
//! (bytes, seconds), `_total` on counters.

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

use crate::domain::Stage;

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StageLabel {
    stage: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct DirectionLabel {
    direction: &'static str,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct CodeLabel {
    code: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StepLabel {
    step: &'static str,
}

/// Buckets of a cloud step's duration: 10 ms to about 45 min, ×3.
fn step_buckets() -> Histogram {
    Histogram::new(exponential_buckets(0.01, 3.0, 15))
}

/// The metrics of one server; shared by its handlers.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    rounds: Family<StageLabel, Gauge>,
    robots_connected: Gauge,
    leases: Gauge,
    transfer_bytes: Family<DirectionLabel, Counter>,
    upload_errors: Family<CodeLabel, Counter>,
    cloud_steps: Family<StepLabel, Histogram, fn() -> Histogram>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// Every metric at zero, registered.
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("parl");
        let rounds = Family::<StageLabel, Gauge>::default();
        registry.register("rounds", "Rounds in each stage", rounds.clone());
        let robots_connected = Gauge::default();
        registry.register(
            "robots_connected",
            "Robots holding at least one open stream (Subscribe, upload or download)",
            robots_connected.clone(),
        );
        let leases = Gauge::default();
        registry.register("leases", "Work items leased to a robot now", leases.clone());
        let transfer_bytes = Family::<DirectionLabel, Counter>::default();
        registry.register(
            "transfer_bytes",
            "Artifact bytes received in uploads (in) and sent in downloads (out)",
            transfer_bytes.clone(),
        );
        let upload_errors = Family::<CodeLabel, Counter>::default();
        registry.register(
            "upload_errors",
            "Uploads refused or broken off, by gRPC status code",
            upload_errors.clone(),
        );
        let cloud_steps: Family<StepLabel, Histogram, fn() -> Histogram> =
            Family::new_with_constructor(step_buckets);
        registry.register(
            "cloud_step_seconds",
            "Duration of the cloud's model work (augmentation, painting, aggregation, training)",
            cloud_steps.clone(),
        );
        let metrics = Self {
            registry,
            rounds,
            robots_connected,
            leases,
            transfer_bytes,
            upload_errors,
            cloud_steps,
        };
        // Series that exist from the start, so a dashboard sees zeros, not gaps.
        for stage in Stage::ALL {
            metrics.set_rounds(stage, 0);
        }
        for direction in ["in", "out"] {
            metrics.add_bytes(direction, 0);
        }
        metrics
    }

    /// Rounds now in `stage`.
    pub fn set_rounds(&self, stage: Stage, rounds: i64) {
        self.rounds
            .get_or_create(&StageLabel {
                stage: stage.name().trim_start_matches("ROUND_STAGE_"),
            })
            .set(rounds);
    }

    /// Robots holding an open stream now.
    pub fn set_robots_connected(&self, robots: usize) {
        self.robots_connected
            .set(i64::try_from(robots).unwrap_or(i64::MAX));
    }

    /// Work items leased now.
    pub fn set_leases(&self, leases: i64) {
        self.leases.set(leases);
    }

    /// Bytes of an upload received.
    pub fn received(&self, bytes: usize) {
        self.add_bytes("in", bytes);
    }

    /// Bytes of a download sent.
    pub fn sent(&self, bytes: usize) {
        self.add_bytes("out", bytes);
    }

    fn add_bytes(&self, direction: &'static str, bytes: usize) {
        self.transfer_bytes
            .get_or_create(&DirectionLabel { direction })
            .inc_by(u64::try_from(bytes).unwrap_or(u64::MAX));
    }

    /// Counts an upload that ended with `status`, and hands the status on.
    pub fn upload_refused(&self, status: tonic::Status) -> tonic::Status {
        self.upload_errors
            .get_or_create(&CodeLabel {
                code: format!("{:?}", status.code()),
            })
            .inc();
        status
    }

    /// Records one run of a cloud step.
    pub fn cloud_step(&self, step: &'static str, took: Duration) {
        self.cloud_steps
            .get_or_create(&StepLabel { step })
            .observe(took.as_secs_f64());
    }

    /// Everything, in the Prometheus text format (0.0.4).
    pub fn encode(&self) -> String {
        let mut text = String::new();
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::prometheus_text::encode(&mut text, &self.registry);
        text
    }
}

/// The `Content-Type` of [`Metrics::encode`]'s answer.
pub const CONTENT_TYPE: &str = prometheus_client::encoding::prometheus_text::CONTENT_TYPE;

#[cfg(test)]
mod tests {
    use super::*;

    fn line<'a>(text: &'a str, series: &str) -> Option<&'a str> {
        text.lines().find(|l| l.starts_with(series))
    }

    #[test]
    fn every_series_is_there_from_the_start_and_counts() {
        let metrics = Metrics::new();
        let text = metrics.encode();
        assert!(
            line(&text, "parl_rounds{stage=\"OPEN\"} 0").is_some(),
            "{text}"
        );
        assert!(line(&text, "parl_transfer_bytes_total{direction=\"in\"} 0").is_some());
        metrics.set_rounds(Stage::Labelling, 3);
        metrics.received(1000);
        metrics.received(24);
        metrics.sent(7);
        metrics.upload_refused(tonic::Status::invalid_argument("bad"));
        metrics.cloud_step("paint", Duration::from_millis(50));
        let text = metrics.encode();
        for series in [
            "parl_rounds{stage=\"LABELLING\"} 3",
            "parl_transfer_bytes_total{direction=\"in\"} 1024",
            "parl_transfer_bytes_total{direction=\"out\"} 7",
            "parl_upload_errors_total{code=\"InvalidArgument\"} 1",
            "parl_cloud_step_seconds_count{step=\"paint\"} 1",
        ] {
            assert!(
                line(&text, series).is_some(),
                "{series} missing from\n{text}"
            );
        }
    }
}

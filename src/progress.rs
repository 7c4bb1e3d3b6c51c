//! What `parl demo` and `parl experiment` show on a terminal: one line per
//! robot (indicatif's `MultiProgress`), each with the robot's latest log
//! event ("local IL epoch  epoch=3 of=12 mse=0.012"), and every other log
//! line printed above them. Robot events are recognised by their `robot`
//! field, which every event of the robot pipeline carries; a robot's
//! warnings and errors are printed as lines too. Not on a terminal, or with
//! `--log-format json`, the logs are plain lines, as from every binary.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use tracing::field::{Field, Visit};
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::filter::{EnvFilter, filter_fn};
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::layer::{Context, Layer, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;

use parl_server::LogFormat;

/// Logs to stderr as [`parl_server::init_tracing`] does, with one line per
/// robot when stderr is a terminal and the format is text.
pub fn init_tracing(format: LogFormat) {
    if format != LogFormat::Text || !std::io::stderr().is_terminal() {
        parl_server::init_tracing(format);
        return;
    }
    let multi = MultiProgress::new();
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let lines = tracing_subscriber::fmt::layer()
        .with_writer(AboveBars(multi.clone()))
        .with_filter(filter_fn(|meta| {
            meta.fields().field("robot").is_none() || *meta.level() <= Level::WARN
        }));
    let _ = tracing_subscriber::registry()
        .with(filter)
        .with(RobotLines::new(multi))
        .with(lines)
        .try_init();
}

/// The layer that keeps each robot's line at its latest event.
#[derive(Debug)]
pub struct RobotLines {
    multi: MultiProgress,
    bars: Mutex<BTreeMap<String, ProgressBar>>,
}

impl RobotLines {
    /// Lines drawn by `multi`.
    pub fn new(multi: MultiProgress) -> Self {
        Self {
            multi,
            bars: Mutex::default(),
        }
    }

    /// The line of `robot`, added the first time it speaks.
    fn bar(&self, robot: &str) -> ProgressBar {
        let mut bars = self.bars.lock().unwrap_or_else(|e| e.into_inner());
        bars.entry(robot.to_owned())
            .or_insert_with(|| {
                let bar = self.multi.add(ProgressBar::new_spinner());
                bar.set_style(
                    ProgressStyle::with_template("{spinner} {prefix:>10} {elapsed:>4} {wide_msg}")
                        .unwrap_or_else(|_| ProgressStyle::default_spinner()),
                );
                bar.set_prefix(robot.to_owned());
                bar.enable_steady_tick(Duration::from_millis(200));
                bar
            })
            .clone()
    }

    /// Each robot's line as it stands (robot, message).
    #[cfg(test)]
    fn lines(&self) -> Vec<(String, String)> {
        let bars = self.bars.lock().unwrap_or_else(|e| e.into_inner());
        bars.iter()
            .map(|(robot, bar)| (robot.clone(), bar.message()))
            .collect()
    }
}

impl<S: Subscriber> Layer<S> for RobotLines {
    fn on_event(&self, event: &Event<'_>, _: Context<'_, S>) {
        let mut fields = Fields::default();
        event.record(&mut fields);
        if let Some(robot) = fields.robot.take() {
            self.bar(&robot).set_message(fields.line());
        }
    }
}

/// An event's fields: its robot, its message and the rest in order.
#[derive(Debug, Default)]
struct Fields {
    robot: Option<String>,
    message: String,
    rest: Vec<(&'static str, String)>,
}

impl Fields {
    fn line(&self) -> String {
        let mut line = self.message.clone();
        for (name, value) in &self.rest {
            let _ = write!(line, " {name}={value}");
        }
        line
    }
}

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        match field.name() {
            "robot" => self.robot = Some(value.to_owned()),
            "message" => self.message = value.to_owned(),
            name => self.rest.push((name, value.to_owned())),
        }
    }

    fn record_f64(&mut self, field: &Field, value: f64) {
        self.rest.push((field.name(), format!("{value:.4}")));
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        let value = format!("{value:?}");
        match field.name() {
            "robot" => self.robot = Some(value),
            "message" => self.message = value,
            name => self.rest.push((name, value)),
        }
    }
}

/// A writer whose lines go above the robots' lines.
#[derive(Debug, Clone)]
struct AboveBars(MultiProgress);

impl<'a> MakeWriter<'a> for AboveBars {
    type Writer = LineWriter;

    fn make_writer(&'a self) -> LineWriter {
        LineWriter {
            multi: self.0.clone(),
            text: Vec::new(),
        }
    }
}

/// One formatted event, printed when the formatter is done with it.
struct LineWriter {
    multi: MultiProgress,
    text: Vec<u8>,
}

impl std::io::Write for LineWriter {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        self.text.extend_from_slice(bytes);
        Ok(bytes.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LineWriter {
    fn drop(&mut self) {
        let text = String::from_utf8_lossy(&self.text);
        let text = text.trim_end();
        if !text.is_empty() {
            let _ = self.multi.println(text);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use indicatif::ProgressDrawTarget;

    #[test]
    fn each_robot_has_one_line_at_its_latest_event() {
        let lines = std::sync::Arc::new(RobotLines::new(MultiProgress::with_draw_target(
            ProgressDrawTarget::hidden(),
        )));
        struct Shared(std::sync::Arc<RobotLines>);
        impl<S: Subscriber> Layer<S> for Shared {
            fn on_event(&self, event: &Event<'_>, ctx: Context<'_, S>) {
                self.0.on_event(event, ctx);
            }
        }
        let subscriber = tracing_subscriber::registry().with(Shared(lines.clone()));
        tracing::subscriber::with_default(subscriber, || {
            let name = "downtown".to_owned();
            tracing::info!(robot = "suburb", epoch = 1, of = 12, "local IL epoch");
            tracing::info!(
                robot = "suburb",
                epoch = 2,
                of = 12,
                mse = 0.5,
                "local IL epoch"
            );
            tracing::info!(robot = %name, "labelling");
            tracing::info!("the cloud paints");
        });
        assert_eq!(
            lines.lines(),
            [
                ("downtown".to_owned(), "labelling".to_owned()),
                (
                    "suburb".to_owned(),
                    "local IL epoch epoch=2 of=12 mse=0.5000".to_owned()
                ),
            ]
        );
    }
}

//! PNG charts of the demo's and the experiment's reports: training-loss
//! curves, grouped bars (held-out MAE per robot and task type, per method)
//! and lines with ± std error bars over a numeric axis (data set size,
//! fleet size).

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{Context as _, Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;

const COLOURS: [RGBColor; 5] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(80, 80, 80),
];

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("chart: {e}")
}

/// DejaVu Sans, compiled in (`fonts/README.md`, its licence in `fonts/LICENSE`): plotters'
/// `ab_glyph` rasteriser draws every label with it, so charts need no fontconfig,
/// freetype or installed font.
const FONT: &[u8] = include_bytes!("fonts/DejaVuSans.ttf");

/// Registers [`FONT`] once per process as "sans-serif", the family the captions ask
/// for and plotters' axis labels default to (other styles fall back to it).
fn register_font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let registered = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if registered {
        Ok(())
    } else {
        Err(anyhow!("chart: the embedded font does not parse"))
    }
}

/// Draws one chart with `draw` on a white canvas of `size` pixels and writes it to
/// `path` as PNG. plotters draws into an RGB buffer that the workspace's `image`
/// encodes: plotters' own PNG writer (`bitmap_encoder`) would build a second, older
/// `image` crate.
fn draw_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, Shift>) -> Result<()>,
) -> Result<()> {
    register_font()?;
    let (w, h) = size;
    let mut rgb = vec![0u8; w as usize * h as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        draw(&root)?;
        root.present().map_err(err)?;
    }
    image::RgbImage::from_raw(w, h, rgb)
        .context("chart: buffer does not match the canvas")?
        .save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", path.display()))
}

/// Every chart's frame: its title, margin and axis label areas.
fn frame<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    title: &str,
) -> ChartBuilder<'a, 'static, DB> {
    let mut builder = ChartBuilder::on(root);
    builder
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60);
    builder
}

/// The legend box, upper right.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
) -> Result<()> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// One line per run: (label, mean MSE per epoch).
pub fn loss_curves(path: &Path, runs: &[(String, Vec<f32>)]) -> Result<()> {
    draw_png(path, (800, 480), |root| {
        let epochs = runs.iter().map(|(_, l)| l.len()).max().unwrap_or(1).max(2);
        let finite = runs
            .iter()
            .flat_map(|(_, l)| l.iter().copied())
            .filter(|v| v.is_finite());
        let y_max = finite.fold(0f32, f32::max).max(1e-4) * 1.1;
        let mut chart = frame(root, "Training loss (MSE) per epoch")
            .build_cartesian_2d(1f32..epochs as f32, 0f32..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_labels(epochs.min(12))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .x_desc("epoch")
            .y_desc("mean MSE")
            .draw()
            .map_err(err)?;
        for (i, (label, losses)) in runs.iter().enumerate() {
            let colour = COLOURS[i % COLOURS.len()];
            let points: Vec<(f32, f32)> = losses
                .iter()
                .enumerate()
                .map(|(e, v)| ((e + 1) as f32, *v))
                .collect();
            chart
                .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(
                    points
                        .into_iter()
                        .map(|p| Circle::new(p, 3, colour.filled())),
                )
                .map_err(err)?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
        Ok(())
    })
}

/// Grouped bars: for each group (robot), one bar per series (policy × task).
/// `series[k] = (label, values per group)`.
pub fn grouped_bars(
    path: &Path,
    title: &str,
    y_desc: &str,
    groups: &[String],
    series: &[(String, Vec<f32>)],
) -> Result<()> {
    draw_png(path, (900, 500), |root| {
        let y_max = series
            .iter()
            .flat_map(|(_, v)| v.iter().copied())
            .filter(|v| v.is_finite())
            .fold(0f32, f32::max)
            .max(1e-3)
            * 1.25;
        let n_series = series.len().max(1) as f32;
        let mut chart = frame(root, title)
            .build_cartesian_2d(0f32..groups.len() as f32, 0f32..y_max)
            .map_err(err)?;
        let names = groups.to_vec();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(groups.len() * 2 + 1)
            .x_label_formatter(&move |x| {
                let i = x.floor() as usize;
                if (x - x.floor() - 0.5).abs() < 0.01 {
                    names.get(i).cloned().unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .y_desc(y_desc)
            .draw()
            .map_err(err)?;
        let width = 0.8 / n_series;
        for (k, (label, values)) in series.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            let bars = values.iter().enumerate().map(|(g, v)| {
                let x0 = g as f32 + 0.1 + k as f32 * width;
                Rectangle::new([(x0, 0.0), (x0 + width * 0.9, *v)], colour.filled())
            });
            chart
                .draw_series(bars)
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled())
                });
        }
        legend(&mut chart)
    })
}

/// Per x: (mean, std), or `None` where nothing was measured.
pub type MeanStdPoints = Vec<Option<(f64, f64)>>;

/// One line per series over numeric `xs`, each point its mean with a
/// vertical bar of ± one standard deviation; `series[k] = (label, per x:
/// (mean, std) or None when not measured)`.
pub fn lines_with_error_bars(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    xs: &[f64],
    series: &[(String, MeanStdPoints)],
) -> Result<()> {
    draw_png(path, (900, 520), |root| {
        let x_lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
        let x_hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let (x_lo, x_hi) = if x_lo.is_finite() && x_hi > x_lo {
            let pad = 0.05 * (x_hi - x_lo);
            (x_lo - pad, x_hi + pad)
        } else {
            (0.0, 1.0)
        };
        let y_max = series
            .iter()
            .flat_map(|(_, v)| v.iter().flatten().map(|(m, s)| m + s))
            .filter(|v| v.is_finite())
            .fold(0f64, f64::max)
            .max(1e-4)
            * 1.2;
        let mut chart = frame(root, title)
            .build_cartesian_2d(x_lo..x_hi, 0f64..y_max)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .draw()
            .map_err(err)?;
        for (k, (label, values)) in series.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            let points: Vec<(f64, f64, f64)> = xs
                .iter()
                .zip(values)
                .filter_map(|(&x, v)| v.map(|(m, s)| (x, m, s)))
                .collect();
            chart
                .draw_series(LineSeries::new(
                    points.iter().map(|&(x, m, _)| (x, m)),
                    colour.stroke_width(2),
                ))
                .map_err(err)?
                .label(label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            // ± std whiskers with caps (plotters' ErrorBar needs a feature
            // that would rebuild plotters for every crate using it).
            let cap = 0.01 * (x_hi - x_lo);
            for &(x, m, s) in &points {
                let (lo, hi) = ((m - s).max(0.0), m + s);
                let whisker = [
                    vec![(x, lo), (x, hi)],
                    vec![(x - cap, lo), (x + cap, lo)],
                    vec![(x - cap, hi), (x + cap, hi)],
                ];
                chart
                    .draw_series(
                        whisker
                            .into_iter()
                            .map(|p| PathElement::new(p, colour.stroke_width(1))),
                    )
                    .map_err(err)?;
                chart
                    .draw_series([Circle::new((x, m), 3, colour.filled())])
                    .map_err(err)?;
            }
        }
        legend(&mut chart)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_draws_its_text_with_the_embedded_font() {
        let dir = tempfile::tempdir().expect("dir");
        let path = dir.path().join("loss.png");
        let runs = [("local IL".to_string(), vec![0.3, 0.2, 0.15])];
        loss_curves(&path, &runs).expect("chart");
        let png = image::open(&path).expect("a PNG").to_rgb8();
        assert_eq!(png.dimensions(), (800, 480));
        // The caption is the only thing drawn in the top band, centred: black glyphs
        // (anti-aliased) there mean the font was found and rasterised.
        let dark = (250..550)
            .flat_map(|x| (0..36).map(move |y| (x, y)))
            .filter(|&(x, y)| png.get_pixel(x, y).0.iter().all(|&c| c < 96))
            .count();
        assert!(dark > 200, "{dark} dark pixels where the caption should be");
    }
}

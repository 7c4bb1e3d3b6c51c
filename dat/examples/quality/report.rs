//! Markdown tables on stdout (and into the output directory) and PNG grids for people.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};

/// A Markdown table, printed as it is pasted into `docs/quality.md`.
#[derive(Debug)]
pub struct Table {
    title: String,
    header: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    pub fn new(title: &str, header: &[&str]) -> Self {
        Self {
            title: title.to_owned(),
            header: header.iter().map(|s| s.to_string()).collect(),
            rows: Vec::new(),
        }
    }

    pub fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }

    pub fn markdown(&self) -> String {
        let mut s = format!("**{}**\n\n| {} |\n|", self.title, self.header.join(" | "));
        s.push_str(&"---|".repeat(self.header.len()));
        s.push('\n');
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.join(" | "));
        }
        s
    }
}

/// Collects a run's tables, prints each as it is finished and writes them all to
/// `<out>/<part>.md` at the end.
#[derive(Debug)]
pub struct Report {
    out: PathBuf,
    path: PathBuf,
    text: String,
}

impl Report {
    pub fn new(out: &Path, part: &str, command: &str) -> Result<Self> {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let text = format!("# quality: {part}\n\n`{command}`\n\n");
        println!("{text}");
        Ok(Self {
            out: out.to_path_buf(),
            path: out.join(format!("{part}.md")),
            text,
        })
    }

    /// The directory images go to.
    pub fn out(&self) -> &Path {
        &self.out
    }

    pub fn note(&mut self, line: &str) {
        println!("{line}");
        self.text.push_str(line);
        self.text.push('\n');
    }

    pub fn table(&mut self, t: &Table) {
        let md = t.markdown();
        println!("\n{md}");
        self.text.push('\n');
        self.text.push_str(&md);
        self.text.push('\n');
    }

    pub fn finish(self) -> Result<()> {
        std::fs::write(&self.path, &self.text)
            .with_context(|| format!("writing {}", self.path.display()))?;
        println!("wrote {}", self.path.display());
        Ok(())
    }
}

/// Cells `rows × cols` of equal-sized images with a 2-pixel white gap, as one image.
pub fn grid(cells: &[Vec<RgbImage>]) -> RgbImage {
    const GAP: u32 = 2;
    let (ch, cw) = cells
        .first()
        .and_then(|r| r.first())
        .map_or((1, 1), |c| (c.height(), c.width()));
    let cols = cells.iter().map(Vec::len).max().unwrap_or(0) as u32;
    let rows = cells.len() as u32;
    let mut img = RgbImage::from_pixel(
        cols * (cw + GAP) - GAP.min(cols * (cw + GAP)),
        rows * (ch + GAP) - GAP.min(rows * (ch + GAP)),
        Rgb([255, 255, 255]),
    );
    for (r, row) in cells.iter().enumerate() {
        for (c, cell) in row.iter().enumerate() {
            image::imageops::replace(
                &mut img,
                cell,
                (c as u32 * (cw + GAP)) as i64,
                (r as u32 * (ch + GAP)) as i64,
            );
        }
    }
    img
}

pub fn save_png(img: &RgbImage, path: &Path) -> Result<()> {
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))?;
    println!(
        "wrote {} ({}x{})",
        path.display(),
        img.width(),
        img.height()
    );
    Ok(())
}

/// An interleaved RGB8 buffer as an image.
pub fn rgb_image(rgb: Vec<u8>, height: usize, width: usize) -> Result<RgbImage> {
    RgbImage::from_raw(width as u32, height as u32, rgb).context("RGB buffer of the wrong size")
}

/// A row-major class-id map in the Cityscapes palette.
pub fn palette_image(classes: &[u8], height: usize, width: usize) -> RgbImage {
    RgbImage::from_fn(width as u32, height as u32, |x, y| {
        Rgb(parl_sim::classes::color(
            classes[y as usize * width + x as usize],
        ))
    })
}

pub fn f(v: f32, digits: usize) -> String {
    format!("{v:.digits$}")
}

pub fn pct(num: usize, den: usize) -> String {
    if den == 0 {
        "–".into()
    } else {
        format!("{:.1} %", 100. * num as f64 / den as f64)
    }
}

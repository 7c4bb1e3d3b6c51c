//! Loader for AirSim recordings (microsoft/AutonomousDrivingCookbook): each run
//! folder holds `airsim_rec.txt`, tab-separated with a header
//! `Timestamp  Speed (kmph)  Throttle  Steering  Brake  Gear  ImageName`, and
//! `images/`. Steering `s ∈ [-1, 1]` (positive right) becomes our torque
//! `(s + 1) / 2`. Newer AirSim writes `ImageFile` with `;`-separated names;
//! the first image is used. Recordings carry no maps and no task type.

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use super::{
    Dataset, DatasetError, Result, Sample, check_resize, check_size, io_err, read_rgb,
    resize_sample,
};

pub const RECORD_FILE: &str = "airsim_rec.txt";

/// Loader options.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct AirSimOptions {
    /// Resize every frame to (height, width).
    pub resize: Option<(u32, u32)>,
}

/// Loads one run folder, or every run folder directly under `root`.
pub fn load(root: &Path, options: &AirSimOptions) -> Result<Dataset> {
    check_resize(root, options.resize)?;
    let runs: Vec<PathBuf> = if root.join(RECORD_FILE).is_file() {
        vec![root.to_path_buf()]
    } else {
        let mut runs: Vec<PathBuf> = fs::read_dir(root)
            .map_err(io_err(root))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join(RECORD_FILE).is_file())
            .collect();
        runs.sort();
        runs
    };
    if runs.is_empty() {
        return Err(DatasetError::Missing {
            path: root.join(RECORD_FILE),
        });
    }
    let mut samples = Vec::new();
    let mut size: Option<(u32, u32)> = None;
    for run in &runs {
        load_run(run, options, &mut size, &mut samples)?;
    }
    Ok(Dataset { samples })
}

fn load_run(
    run: &Path,
    options: &AirSimOptions,
    size: &mut Option<(u32, u32)>,
    out: &mut Vec<Sample>,
) -> Result<()> {
    let path = run.join(RECORD_FILE);
    let environment = run
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("airsim")
        .to_string();
    let file = File::open(&path).map_err(io_err(&path))?;
    let mut reader = csv::ReaderBuilder::new()
        .delimiter(b'\t')
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(file);
    let row_err = |line: u64, message: String| DatasetError::Row {
        path: path.clone(),
        line,
        message,
    };
    let headers = reader
        .headers()
        .map_err(|e| row_err(e.position().map_or(1, |p| p.line()), e.to_string()))?
        .clone();
    let steering = headers
        .iter()
        .position(|h| h == "Steering")
        .ok_or_else(|| row_err(1, "no Steering column".into()))?;
    let image = headers
        .iter()
        .position(|h| h == "ImageName" || h == "ImageFile")
        .ok_or_else(|| row_err(1, "no ImageName (or ImageFile) column".into()))?;
    for record in reader.records() {
        let record = record.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            let message = match e.kind() {
                csv::ErrorKind::UnequalLengths {
                    expected_len, len, ..
                } => {
                    format!("{len} fields, expected {expected_len}")
                }
                _ => e.to_string(),
            };
            row_err(line, message)
        })?;
        let line = record.position().map_or(0, |p| p.line());
        let s_text = record.get(steering).unwrap_or("");
        let s: f32 = s_text
            .parse()
            .map_err(|_| row_err(line, format!("steering {s_text:?} is not a number")))?;
        if !(-1.0..=1.0).contains(&s) {
            return Err(row_err(line, format!("steering {s} outside [-1, 1]")));
        }
        let name = record
            .get(image)
            .unwrap_or("")
            .split(';')
            .next()
            .unwrap_or("")
            .trim();
        if name.is_empty() || name.contains(['/', '\\']) {
            return Err(row_err(line, format!("invalid image name {name:?}")));
        }
        let image_path = run.join("images").join(name);
        let rgb = read_rgb(&image_path)?;
        let mut sample = Sample {
            name: name.trim_end_matches(".png").to_string(),
            rgb,
            semantic: None,
            instance: None,
            torque: Some((s + 1.0) / 2.0),
            task: None,
            environment: environment.clone(),
        };
        match options.resize {
            Some((h, w)) => resize_sample(&mut sample, h, w),
            None => match *size {
                Some(expected) => check_size(&image_path, sample.rgb.dimensions(), expected)?,
                None => *size = Some(sample.size()),
            },
        }
        out.push(sample);
    }
    Ok(())
}

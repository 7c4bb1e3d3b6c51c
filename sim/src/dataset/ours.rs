//! Our directory format (read and write):
//!
//! ```text
//! DIR/manifest.json   {"format": "parl-dataset", "version": 1, "height", "width", ...}
//! DIR/labels.csv      frame,torque,task,environment   (one row per frame)
//! DIR/frames/NAME.png     RGB
//! DIR/semantic/NAME.png   8-bit class ids (optional per frame)
//! DIR/instance/NAME.png   16-bit instance ids (optional per frame)
//! ```
//!
//! `frame` is the PNG file name; `torque` and `task` may be empty (unlabelled
//! frames). A frame's maps are present when its files exist.

use std::collections::BTreeSet;
use std::fs::{self, File};
use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};

use super::{
    DatasetError, Result, Sample, check_size, io_err, read_gray8, read_gray16, read_rgb, save_png,
    validate_instance, validate_semantic,
};
use crate::classes::NUM_CLASSES;
use crate::frames::Frame;
use crate::render::{InstanceMap, SemanticMap};
use crate::world::Task;

pub const FORMAT: &str = "parl-dataset";
/// Current version; readers accept versions up to this one.
pub const VERSION: u32 = 1;
pub const MANIFEST: &str = "manifest.json";
pub const LABELS: &str = "labels.csv";
pub const LABEL_COLUMNS: [&str; 4] = ["frame", "torque", "task", "environment"];

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub height: u32,
    pub width: u32,
    pub frames: usize,
    pub with_semantic: usize,
    pub with_instance: usize,
    /// Size of the class table the maps use ([`NUM_CLASSES`]).
    pub num_classes: usize,
    pub environments: Vec<String>,
    /// Who wrote it (e.g. `parl-sim 0.1.0`).
    pub generator: String,
}

/// Writes a dataset incrementally (frames stream in; the manifest is written by
/// [`DatasetWriter::finish`]).
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    labels: csv::Writer<File>,
    manifest: Manifest,
    environments: BTreeSet<String>,
}

impl DatasetWriter {
    /// Creates `dir` (and its subfolders) for frames of `height`×`width`.
    pub fn create(dir: &Path, height: u32, width: u32) -> Result<Self> {
        for sub in ["frames", "semantic", "instance"] {
            let p = dir.join(sub);
            fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        let labels_path = dir.join(LABELS);
        let file = File::create(&labels_path).map_err(io_err(&labels_path))?;
        let mut labels = csv::Writer::from_writer(file);
        labels
            .write_record(LABEL_COLUMNS)
            .map_err(|e| csv_err(&labels_path, e))?;
        Ok(DatasetWriter {
            dir: dir.to_path_buf(),
            labels,
            manifest: Manifest {
                format: FORMAT.to_string(),
                version: VERSION,
                height,
                width,
                frames: 0,
                with_semantic: 0,
                with_instance: 0,
                num_classes: NUM_CLASSES,
                environments: Vec::new(),
                generator: format!("parl-sim {}", env!("CARGO_PKG_VERSION")),
            },
            environments: BTreeSet::new(),
        })
    }

    pub fn push(&mut self, s: &Sample) -> Result<()> {
        self.write_parts(
            &s.rgb,
            s.semantic.as_ref(),
            s.instance.as_ref(),
            s.torque,
            s.task,
            &s.environment,
        )
    }

    pub fn push_frame(&mut self, f: &Frame) -> Result<()> {
        self.write_parts(
            &f.rgb,
            Some(&f.semantic),
            Some(&f.instance),
            Some(f.torque),
            Some(f.task),
            &f.environment,
        )
    }

    fn write_parts(
        &mut self,
        rgb: &RgbImage,
        semantic: Option<&SemanticMap>,
        instance: Option<&InstanceMap>,
        torque: Option<f32>,
        task: Option<Task>,
        environment: &str,
    ) -> Result<()> {
        let name = format!("{:06}.png", self.manifest.frames);
        let expected = (self.manifest.height, self.manifest.width);
        let frame_path = self.dir.join("frames").join(&name);
        check_size(&frame_path, rgb.dimensions(), expected)?;
        save_png(&frame_path, rgb)?;
        if let Some(m) = semantic {
            let p = self.dir.join("semantic").join(&name);
            check_size(&p, m.dimensions(), expected)?;
            save_png(&p, m)?;
            self.manifest.with_semantic += 1;
        }
        if let Some(m) = instance {
            let p = self.dir.join("instance").join(&name);
            check_size(&p, m.dimensions(), expected)?;
            save_png(&p, m)?;
            self.manifest.with_instance += 1;
        }
        let torque = torque.map(|t| t.to_string()).unwrap_or_default();
        let task = task.map(|t| t.as_str()).unwrap_or_default();
        let labels_path = self.dir.join(LABELS);
        self.labels
            .write_record([name.as_str(), &torque, task, environment])
            .map_err(|e| csv_err(&labels_path, e))?;
        self.environments.insert(environment.to_string());
        self.manifest.frames += 1;
        Ok(())
    }

    /// Flushes `labels.csv` and writes `manifest.json`.
    pub fn finish(mut self) -> Result<Manifest> {
        let labels_path = self.dir.join(LABELS);
        self.labels.flush().map_err(io_err(&labels_path))?;
        self.manifest.environments = self.environments.into_iter().collect();
        let path = self.dir.join(MANIFEST);
        let json =
            serde_json::to_string_pretty(&self.manifest).map_err(|e| DatasetError::Manifest {
                path: path.clone(),
                message: e.to_string(),
            })?;
        fs::write(&path, json).map_err(io_err(&path))?;
        Ok(self.manifest)
    }
}

/// Writes a whole dataset to `dir` (all samples must have one size).
pub fn write(dir: &Path, dataset: &super::Dataset) -> Result<Manifest> {
    let (h, w) = dataset
        .resolution()
        .unwrap_or((crate::render::DEFAULT_HEIGHT, crate::render::DEFAULT_WIDTH));
    let mut writer = DatasetWriter::create(dir, h, w)?;
    for s in dataset.iter() {
        writer.push(s)?;
    }
    writer.finish()
}

fn csv_err(path: &Path, e: csv::Error) -> DatasetError {
    let line = e.position().map_or(0, |p| p.line());
    match e.into_kind() {
        csv::ErrorKind::Io(source) => io_err(path)(source),
        kind => DatasetError::Row {
            path: path.to_path_buf(),
            line,
            message: match kind {
                csv::ErrorKind::UnequalLengths {
                    expected_len, len, ..
                } => {
                    format!("{len} fields, expected {expected_len}")
                }
                other => format!("{other:?}"),
            },
        },
    }
}

/// Reads the manifest and checks format and version.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST);
    let text = fs::read_to_string(&path).map_err(io_err(&path))?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| DatasetError::Manifest {
        path: path.clone(),
        message: e.to_string(),
    })?;
    if manifest.format != FORMAT {
        return Err(DatasetError::Manifest {
            path,
            message: format!("format {:?}, expected {FORMAT:?}", manifest.format),
        });
    }
    if manifest.version == 0 || manifest.version > VERSION {
        return Err(DatasetError::Manifest {
            path,
            message: format!(
                "version {} not supported (this reader reads 1..={VERSION})",
                manifest.version
            ),
        });
    }
    Ok(manifest)
}

/// Reads a dataset written by [`write`] / [`DatasetWriter`], validating every
/// image (size, class ids, instance ids) and label row.
pub fn read(dir: &Path) -> Result<super::Dataset> {
    let manifest = read_manifest(dir)?;
    let expected = (manifest.height, manifest.width);
    let labels_path = dir.join(LABELS);
    let file = File::open(&labels_path).map_err(io_err(&labels_path))?;
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .from_reader(file);
    let headers = reader
        .headers()
        .map_err(|e| csv_err(&labels_path, e))?
        .clone();
    let column = |name: &str| {
        headers
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| DatasetError::Row {
                path: labels_path.clone(),
                line: 1,
                message: format!(
                    "missing column {name:?} (expected {})",
                    LABEL_COLUMNS.join(",")
                ),
            })
    };
    let [c_frame, c_torque, c_task, c_env] = [
        column("frame")?,
        column("torque")?,
        column("task")?,
        column("environment")?,
    ];
    let mut samples = Vec::new();
    for record in reader.records() {
        let record = record.map_err(|e| csv_err(&labels_path, e))?;
        let line = record.position().map_or(0, |p| p.line());
        let row_err = |message: String| DatasetError::Row {
            path: labels_path.clone(),
            line,
            message,
        };
        let field = |i: usize| record.get(i).unwrap_or("").trim();
        let name = field(c_frame);
        if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
            return Err(row_err(format!("invalid frame name {name:?}")));
        }
        let torque = match field(c_torque) {
            "" => None,
            t => {
                let v: f32 = t
                    .parse()
                    .map_err(|_| row_err(format!("torque {t:?} is not a number")))?;
                if !(0.0..=1.0).contains(&v) {
                    return Err(row_err(format!("torque {v} outside [0, 1]")));
                }
                Some(v)
            }
        };
        let task = match field(c_task) {
            "" => None,
            t => Some(t.parse::<Task>().map_err(|e| row_err(e.to_string()))?),
        };
        let frame_path = dir.join("frames").join(name);
        let rgb = read_rgb(&frame_path)?;
        check_size(&frame_path, rgb.dimensions(), expected)?;
        let sem_path = dir.join("semantic").join(name);
        let semantic = if sem_path.exists() {
            let m = read_gray8(&sem_path)?;
            check_size(&sem_path, m.dimensions(), expected)?;
            validate_semantic(&sem_path, &m)?;
            Some(m)
        } else {
            None
        };
        let inst_path = dir.join("instance").join(name);
        let instance = if inst_path.exists() {
            let m = read_gray16(&inst_path)?;
            check_size(&inst_path, m.dimensions(), expected)?;
            validate_instance(&inst_path, &m, semantic.as_ref())?;
            Some(m)
        } else {
            None
        };
        samples.push(Sample {
            name: name.trim_end_matches(".png").to_string(),
            rgb,
            semantic,
            instance,
            torque,
            task,
            environment: field(c_env).to_string(),
        });
    }
    if samples.len() != manifest.frames {
        return Err(DatasetError::Manifest {
            path: dir.join(MANIFEST),
            message: format!(
                "lists {} frames, {} has {}",
                manifest.frames,
                LABELS,
                samples.len()
            ),
        });
    }
    Ok(super::Dataset { samples })
}

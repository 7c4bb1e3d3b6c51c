//! Loader for the Cityscapes layout (`cityscapesScripts/helpers/labels.py`):
//!
//! ```text
//! ROOT/leftImg8bit/SPLIT/CITY/CITY_SEQ_FRAME_leftImg8bit.png
//! ROOT/gtFine/SPLIT/CITY/CITY_SEQ_FRAME_gtFine_labelIds.png      ids 0–33
//! ROOT/gtFine/SPLIT/CITY/CITY_SEQ_FRAME_gtFine_instanceIds.png   label*1000+k or label
//! ```
//!
//! Label ids become our train ids ([`classes::cityscapes_label_to_train`]);
//! instance ids `label*1000 + k` become `train*1000 + k` for thing classes, and
//! stuff becomes 0, so maps follow the same conventions as the world's. Without
//! a `gtFine/SPLIT` folder (e.g. the test split) samples have no maps. There is
//! no steering in Cityscapes: `torque` and `task` are `None`.

use std::fs;
use std::path::{Path, PathBuf};

use image::Luma;

use super::{
    Dataset, DatasetError, Result, Sample, check_resize, check_size, io_err, read_gray8,
    read_gray16, read_rgb, resize_sample,
};
use crate::classes::{self, INSTANCE_DIVISOR};
use crate::render::{InstanceMap, SemanticMap};

const IMAGE_SUFFIX: &str = "_leftImg8bit.png";

/// Loader options.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CityscapesOptions {
    /// Resize every sample to (height, width) (Cityscapes is 1024×2048).
    pub resize: Option<(u32, u32)>,
    /// Read at most this many samples.
    pub limit: Option<usize>,
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out: Vec<PathBuf> = fs::read_dir(dir)
        .map_err(io_err(dir))?
        .map(|e| e.map(|e| e.path()).map_err(io_err(dir)))
        .collect::<Result<_>>()?;
    out.sort();
    Ok(out)
}

/// Loads `split` (e.g. `train`, `val`) of a Cityscapes-layout tree.
pub fn load(root: &Path, split: &str, options: &CityscapesOptions) -> Result<Dataset> {
    check_resize(root, options.resize)?;
    let images = root.join("leftImg8bit").join(split);
    if !images.is_dir() {
        return Err(DatasetError::Missing { path: images });
    }
    let gt = root.join("gtFine").join(split);
    let has_gt = gt.is_dir();
    let mut samples = Vec::new();
    for city_dir in sorted_entries(&images)?.into_iter().filter(|p| p.is_dir()) {
        let city = city_dir
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        for image_path in sorted_entries(&city_dir)? {
            let Some(prefix) = image_path
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(IMAGE_SUFFIX))
            else {
                continue;
            };
            if options.limit.is_some_and(|l| samples.len() >= l) {
                break;
            }
            let rgb = read_rgb(&image_path)?;
            let size = (rgb.height(), rgb.width());
            let (semantic, instance) = if has_gt {
                let label_path = gt.join(&city).join(format!("{prefix}_gtFine_labelIds.png"));
                let inst_path = gt
                    .join(&city)
                    .join(format!("{prefix}_gtFine_instanceIds.png"));
                let labels = read_gray8(&label_path)?;
                check_size(&label_path, labels.dimensions(), size)?;
                let ids = read_gray16(&inst_path)?;
                check_size(&inst_path, ids.dimensions(), size)?;
                (
                    Some(map_labels(&label_path, &labels)?),
                    Some(map_instances(&inst_path, &ids)?),
                )
            } else {
                (None, None)
            };
            let mut sample = Sample {
                name: prefix.to_string(),
                rgb,
                semantic,
                instance,
                torque: None,
                task: None,
                environment: city.clone(),
            };
            if let Some((h, w)) = options.resize {
                resize_sample(&mut sample, h, w);
            }
            samples.push(sample);
        }
    }
    if samples.is_empty() {
        return Err(DatasetError::Layout {
            path: images,
            message: format!("no CITY/*{IMAGE_SUFFIX} images"),
        });
    }
    Ok(Dataset { samples })
}

/// `labelIds` → train ids.
pub fn map_labels(path: &Path, labels: &SemanticMap) -> Result<SemanticMap> {
    let mut lut = [None; 256];
    for (id, slot) in lut.iter_mut().enumerate() {
        *slot = classes::cityscapes_label_to_train(id as u8);
    }
    let mut out = SemanticMap::new(labels.width(), labels.height());
    for (x, y, p) in labels.enumerate_pixels() {
        let id = p.0[0];
        let train = lut[id as usize].ok_or_else(|| DatasetError::UnknownClass {
            path: path.to_path_buf(),
            x,
            y,
            id: id as u32,
        })?;
        out.put_pixel(x, y, Luma([train]));
    }
    Ok(out)
}

/// `instanceIds` (`label*1000 + k` or plain label) → ours (`train*1000 + k`, 0).
pub fn map_instances(path: &Path, ids: &InstanceMap) -> Result<InstanceMap> {
    let mut out = InstanceMap::new(ids.width(), ids.height());
    for (x, y, p) in ids.enumerate_pixels() {
        let v = p.0[0];
        let (label, k) = if v >= INSTANCE_DIVISOR {
            (v / INSTANCE_DIVISOR, Some(v % INSTANCE_DIVISOR))
        } else {
            (v, None)
        };
        let train = u8::try_from(label)
            .ok()
            .and_then(classes::cityscapes_label_to_train)
            .ok_or(DatasetError::UnknownClass {
                path: path.to_path_buf(),
                x,
                y,
                id: label as u32,
            })?;
        let ours = match k {
            Some(k) if classes::is_thing(train) => classes::instance_id(train, k),
            _ => classes::NO_INSTANCE,
        };
        out.put_pixel(x, y, Luma([ours]));
    }
    Ok(out)
}

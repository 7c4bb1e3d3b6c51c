//! Datasets in memory and on disk.
//!
//! [`Dataset`] is what the rest of PARL consumes (the DAT models in `dat/`, the
//! robots in `client/`): plain samples, each an RGB frame with optional maps and
//! optional labels, because real data is partial — a robot may have frames
//! without maps (it segments them itself), Cityscapes has maps but no steering,
//! an AirSim recording has steering but no maps.
//!
//! On disk: [`ours`] (our format, read and write), [`cityscapes`] (the
//! Cityscapes layout, read) and [`airsim`] (AirSim recordings, read). Every bad
//! input becomes a [`DatasetError`] naming the file (and line or pixel).

pub mod airsim;
pub mod cityscapes;
pub mod ours;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{DynamicImage, ImageBuffer, Luma, RgbImage};

use crate::classes;
use crate::frames::Frame;
use crate::render::{InstanceMap, SemanticMap};
use crate::world::Task;

/// One sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Identifier within its dataset (file stem).
    pub name: String,
    pub rgb: RgbImage,
    /// Class ids of [`crate::classes`] (same size as `rgb`).
    pub semantic: Option<SemanticMap>,
    /// `class_id * 1000 + k` for thing pixels, 0 elsewhere (same size as `rgb`).
    pub instance: Option<InstanceMap>,
    /// Steering torque in [0, 1] (0.5 straight, < 0.5 left, > 0.5 right).
    pub torque: Option<f32>,
    pub task: Option<Task>,
    /// Environment (ours), city (Cityscapes) or run folder (AirSim).
    pub environment: String,
}

impl Sample {
    /// Image height and width.
    pub fn size(&self) -> (u32, u32) {
        (self.rgb.height(), self.rgb.width())
    }
}

impl From<Frame> for Sample {
    fn from(f: Frame) -> Self {
        Sample {
            name: String::new(),
            rgb: f.rgb,
            semantic: Some(f.semantic),
            instance: Some(f.instance),
            torque: Some(f.torque),
            task: Some(f.task),
            environment: f.environment,
        }
    }
}

/// A set of samples, in a stable order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dataset {
    pub samples: Vec<Sample>,
}

impl Dataset {
    /// Frames become samples named by their index.
    pub fn from_frames(frames: impl IntoIterator<Item = Frame>) -> Self {
        let samples = frames
            .into_iter()
            .enumerate()
            .map(|(i, f)| Sample {
                name: format!("{i:06}"),
                ..Sample::from(f)
            })
            .collect();
        Dataset { samples }
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    pub fn iter(&self) -> std::slice::Iter<'_, Sample> {
        self.samples.iter()
    }

    /// Samples that carry a steering torque (for imitation learning).
    pub fn labelled(&self) -> impl Iterator<Item = &Sample> {
        self.samples.iter().filter(|s| s.torque.is_some())
    }

    /// Samples that carry a semantic map (for segmenter and generator training).
    pub fn with_maps(&self) -> impl Iterator<Item = &Sample> {
        self.samples.iter().filter(|s| s.semantic.is_some())
    }

    /// Number of samples per task type (untagged samples are not counted).
    pub fn task_counts(&self) -> BTreeMap<Task, usize> {
        let mut counts = BTreeMap::new();
        for t in self.samples.iter().filter_map(|s| s.task) {
            *counts.entry(t).or_insert(0) += 1;
        }
        counts
    }

    /// (height, width) of the first sample.
    pub fn resolution(&self) -> Option<(u32, u32)> {
        self.samples.first().map(Sample::size)
    }
}

/// Why a dataset could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: missing file", path.display())]
    Missing { path: PathBuf },
    #[error("{}: unreadable image: {source}", path.display())]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{}: {found}, expected {expected}", path.display())]
    PixelFormat {
        path: PathBuf,
        found: String,
        expected: &'static str,
    },
    #[error("{}: size {found_h}x{found_w} (HxW), expected {expected_h}x{expected_w}", path.display())]
    Size {
        path: PathBuf,
        expected_h: u32,
        expected_w: u32,
        found_h: u32,
        found_w: u32,
    },
    #[error("{}: pixel (x {x}, y {y}) has unknown class id {id}", path.display())]
    UnknownClass {
        path: PathBuf,
        x: u32,
        y: u32,
        id: u32,
    },
    #[error("{}: pixel (x {x}, y {y}) has invalid instance id {id}: {reason}", path.display())]
    InvalidInstance {
        path: PathBuf,
        x: u32,
        y: u32,
        id: u32,
        reason: &'static str,
    },
    #[error("{}:{line}: {message}", path.display())]
    Row {
        path: PathBuf,
        line: u64,
        message: String,
    },
    #[error("{}: {message}", path.display())]
    Manifest { path: PathBuf, message: String },
    #[error("{}: {message}", path.display())]
    Layout { path: PathBuf, message: String },
}

pub type Result<T, E = DatasetError> = std::result::Result<T, E>;

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| {
        if source.kind() == std::io::ErrorKind::NotFound {
            DatasetError::Missing {
                path: path.to_path_buf(),
            }
        } else {
            DatasetError::Io {
                path: path.to_path_buf(),
                source,
            }
        }
    }
}

fn open_image(path: &Path) -> Result<DynamicImage> {
    if !path.is_file() {
        return Err(DatasetError::Missing {
            path: path.to_path_buf(),
        });
    }
    let reader = image::ImageReader::open(path)
        .map_err(io_err(path))?
        .with_guessed_format()
        .map_err(io_err(path))?;
    reader.decode().map_err(|source| DatasetError::Image {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a colour image (any colour type is converted to 8-bit RGB).
pub(crate) fn read_rgb(path: &Path) -> Result<RgbImage> {
    Ok(open_image(path)?.to_rgb8())
}

/// Reads a label image that must be 8-bit grayscale (ids must not be
/// converted from colour).
pub(crate) fn read_gray8(path: &Path) -> Result<SemanticMap> {
    match open_image(path)? {
        DynamicImage::ImageLuma8(m) => Ok(m),
        other => Err(DatasetError::PixelFormat {
            path: path.to_path_buf(),
            found: format!("{:?}", other.color()),
            expected: "8-bit grayscale",
        }),
    }
}

/// Reads an id image stored as 16-bit (or 8-bit) grayscale.
pub(crate) fn read_gray16(path: &Path) -> Result<InstanceMap> {
    match open_image(path)? {
        DynamicImage::ImageLuma16(m) => Ok(m),
        DynamicImage::ImageLuma8(m) => Ok(ImageBuffer::from_fn(m.width(), m.height(), |x, y| {
            Luma([m.get_pixel(x, y).0[0] as u16])
        })),
        other => Err(DatasetError::PixelFormat {
            path: path.to_path_buf(),
            found: format!("{:?}", other.color()),
            expected: "16-bit grayscale",
        }),
    }
}

pub(crate) fn check_size(
    path: &Path,
    (w, h): (u32, u32),
    (expected_h, expected_w): (u32, u32),
) -> Result<()> {
    if (h, w) == (expected_h, expected_w) {
        Ok(())
    } else {
        Err(DatasetError::Size {
            path: path.to_path_buf(),
            expected_h,
            expected_w,
            found_h: h,
            found_w: w,
        })
    }
}

/// Every pixel a known class id or [`classes::IGNORE`].
pub(crate) fn validate_semantic(path: &Path, map: &SemanticMap) -> Result<()> {
    match map
        .enumerate_pixels()
        .find(|(_, _, p)| !classes::is_valid(p.0[0]))
    {
        Some((x, y, p)) => Err(DatasetError::UnknownClass {
            path: path.to_path_buf(),
            x,
            y,
            id: p.0[0] as u32,
        }),
        None => Ok(()),
    }
}

/// Every instance 0 or a thing instance whose class matches the semantic map.
pub(crate) fn validate_instance(
    path: &Path,
    inst: &InstanceMap,
    sem: Option<&SemanticMap>,
) -> Result<()> {
    for (x, y, p) in inst.enumerate_pixels() {
        let id = p.0[0];
        let bad = |reason| DatasetError::InvalidInstance {
            path: path.to_path_buf(),
            x,
            y,
            id: id as u32,
            reason,
        };
        if !classes::is_valid_instance(id) {
            return Err(bad("not 0 or a thing class * 1000 + k"));
        }
        if let (Some(sem), Some(class)) = (sem, classes::instance_class(id))
            && sem.get_pixel(x, y).0[0] != class
        {
            return Err(bad("its class differs from the semantic map"));
        }
    }
    Ok(())
}

pub(crate) fn save_png<P, C>(path: &Path, img: &ImageBuffer<P, C>) -> Result<()>
where
    P: image::PixelWithColorType,
    [P::Subpixel]: image::EncodableLayout,
    C: std::ops::Deref<Target = [P::Subpixel]>,
{
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|source| match source {
            image::ImageError::IoError(e) => io_err(path)(e),
            source => DatasetError::Image {
                path: path.to_path_buf(),
                source,
            },
        })
}

/// Checks a requested resize target (both sides at least 1 pixel).
pub(crate) fn check_resize(root: &Path, resize: Option<(u32, u32)>) -> Result<()> {
    match resize {
        Some((h, w)) if h == 0 || w == 0 => Err(DatasetError::Layout {
            path: root.to_path_buf(),
            message: format!("cannot resize to {h}x{w}"),
        }),
        _ => Ok(()),
    }
}

/// Resizes a sample's images to (height, width): bilinear for RGB, nearest for
/// maps (ids must not blend).
pub fn resize_sample(sample: &mut Sample, height: u32, width: u32) {
    use image::imageops::{FilterType, resize};
    if sample.size() == (height, width) {
        return;
    }
    sample.rgb = resize(&sample.rgb, width, height, FilterType::Triangle);
    if let Some(m) = &sample.semantic {
        sample.semantic = Some(resize(m, width, height, FilterType::Nearest));
    }
    if let Some(m) = &sample.instance {
        sample.instance = Some(resize(m, width, height, FilterType::Nearest));
    }
}

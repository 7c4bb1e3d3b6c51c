//! The robot's MAP_BUNDLE: the semantic and instance maps of its training
//! frames, the only view of its data that leaves the robot (design,
//! "Privacy"; paper §III: the cloud augments maps, never frames). The RGB
//! frame is deliberately not an input of anything here.

use std::io::Cursor;

use image::{DynamicImage, ImageFormat};
use parl_proto::bundle::{BundleError, BundleIndex, BundleWriter, Layer, VERSION};
use parl_sim::dataset::Sample;

/// Why a bundle could not be built.
#[derive(Debug, thiserror::Error)]
pub enum MapBundleError {
    /// No training frame has both maps.
    #[error("no training frame has semantic and instance maps to upload")]
    NoMaps,
    /// Maps of different sizes.
    #[error("frame {name}: maps are {found:?}, the bundle is {expected:?}")]
    Size {
        /// Frame.
        name: String,
        /// Its size.
        found: (u32, u32),
        /// The bundle's size.
        expected: (u32, u32),
    },
    /// PNG encoding failed.
    #[error("encoding frame {name} as PNG: {source}")]
    Png {
        /// Frame.
        name: String,
        /// Why.
        source: image::ImageError,
    },
    /// Bundle format error.
    #[error(transparent)]
    Bundle(#[from] BundleError),
}

fn png(image: DynamicImage, name: &str) -> Result<Vec<u8>, MapBundleError> {
    let mut out = Cursor::new(Vec::new());
    image
        .write_to(&mut out, ImageFormat::Png)
        .map_err(|source| MapBundleError::Png {
            name: name.to_owned(),
            source,
        })?;
    Ok(out.into_inner())
}

/// Bundle bytes with layers `semantic` (8-bit) and `instance` (16-bit) of
/// every sample that has both maps, and their task tags when every one has a
/// task; returns the bytes and the frame count.
pub fn build<'a>(
    samples: impl IntoIterator<Item = &'a Sample>,
) -> Result<(Vec<u8>, usize), MapBundleError> {
    let with_maps: Vec<(&Sample, _, _)> = samples
        .into_iter()
        .filter_map(|s| Some((s, s.semantic.as_ref()?, s.instance.as_ref()?)))
        .collect();
    let Some((_, first, _)) = with_maps.first() else {
        return Err(MapBundleError::NoMaps);
    };
    let (height, width) = (first.height(), first.width());
    let frames = with_maps
        .iter()
        .enumerate()
        .map(|(i, (s, _, _))| {
            if s.name.is_empty() {
                format!("frame{i:05}")
            } else {
                s.name.clone()
            }
        })
        .collect::<Vec<_>>();
    // Tags only when every frame has one: a partly tagged bundle would make
    // the untagged frames look like a situation the robot never saw.
    let tasks = with_maps
        .iter()
        .map(|(s, _, _)| s.task.map(|t| t.as_str().to_owned()))
        .collect::<Option<Vec<_>>>()
        .unwrap_or_default();
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Semantic, Layer::Instance],
        height,
        width,
        frames: frames.clone(),
        source: Vec::new(),
        tasks,
    };
    let mut writer = BundleWriter::new(Vec::new(), index)?;
    for ((_, semantic, instance), name) in with_maps.iter().zip(&frames) {
        for found in [semantic.dimensions(), instance.dimensions()] {
            if found != (width, height) {
                return Err(MapBundleError::Size {
                    name: name.clone(),
                    found: (found.1, found.0),
                    expected: (height, width),
                });
            }
        }
        let sem = png(DynamicImage::ImageLuma8((*semantic).clone()), name)?;
        let inst = png(DynamicImage::ImageLuma16((*instance).clone()), name)?;
        writer.push_frame(&[&sem, &inst])?;
    }
    let n = frames.len();
    Ok((writer.finish()?, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_proto::bundle::BundleSplitter;
    use parl_sim::frames::{RecordingConfig, record};

    #[test]
    fn bundle_holds_grey_maps_of_every_frame_and_no_image_layer() {
        let env = parl_sim::environments::by_name("suburb").expect("built-in");
        let cfg = RecordingConfig {
            height: 16,
            width: 32,
            ..RecordingConfig::default()
        };
        let samples: Vec<Sample> = record(&env, 1, 4, cfg)
            .into_iter()
            .map(Sample::from)
            .collect();
        let (bytes, n) = build(&samples).expect("bundle");
        assert_eq!(n, 4);
        let mut splitter = BundleSplitter::new();
        let members = splitter.feed(&bytes).expect("members");
        let index = splitter.finish().expect("complete");
        assert_eq!(index.layers, vec![Layer::Semantic, Layer::Instance]);
        assert_eq!((index.height, index.width, index.frames.len()), (16, 32, 4));
        let tasks: Vec<String> = samples
            .iter()
            .map(|s| {
                s.task
                    .expect("recorded frames are tagged")
                    .as_str()
                    .to_owned()
            })
            .collect();
        assert_eq!(index.tasks, tasks);
        assert_eq!(members.len(), 8);
        for m in &members {
            let img = image::load_from_memory(&m.png).expect("png");
            assert!(!img.color().has_color());
        }
        let first = image::load_from_memory(&members[0].png)
            .expect("png")
            .to_luma8();
        assert_eq!(&first, samples[0].semantic.as_ref().expect("map"));
    }

    #[test]
    fn frames_without_maps_are_refused_with_a_typed_error() {
        let env = parl_sim::environments::by_name("suburb").expect("built-in");
        let cfg = RecordingConfig {
            height: 16,
            width: 32,
            ..RecordingConfig::default()
        };
        let mut s = Sample::from(record(&env, 1, 1, cfg).remove(0));
        s.semantic = None;
        assert!(matches!(build([&s]), Err(MapBundleError::NoMaps)));
    }
}

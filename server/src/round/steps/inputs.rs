//! Reading the round's inputs: which artifacts each robot handed in, stored
//! blobs, map bundles and image sets decoded into pixels, and writing
//! bundles back.

use std::io::Cursor;

use image::{DynamicImage, ImageBuffer, ImageFormat, Luma, Rgb};
use parl_dat::checkpoint::{ParameterSet, TensorSpecs, validate_safetensors};
use parl_proto::bundle::{BundleIndex, BundleSplitter, BundleWriter, FrameSource, Layer, VERSION};
use parl_proto::v1::ArtifactKind;

use crate::domain::{WorkKind, WorkState};

use super::{CloudError, CloudResult};
use crate::store::{Store, WorkRow};

/// What one robot handed in with its UPLOAD_ARTIFACTS item.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotUploads {
    /// Client id.
    pub robot: i64,
    /// The UPLOAD_ARTIFACTS item.
    pub work_id: i64,
    /// Its STYLE_HEAD H_j.
    pub head: String,
    /// Its DISCRIMINATOR D_j.
    pub discriminator: String,
    /// Its MAP_BUNDLE.
    pub map_bundle: String,
}

/// The decoded maps of one frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MapFrame {
    /// Frame name.
    pub name: String,
    /// Class ids, row-major.
    pub semantic: Vec<u8>,
    /// Instance ids, row-major.
    pub instances: Vec<u32>,
}

/// Parsed JSON of a work item.
pub fn json_of(text: &str, what: &str) -> CloudResult<serde_json::Value> {
    serde_json::from_str(if text.trim().is_empty() { "{}" } else { text })
        .map_err(|e| CloudError::Task(format!("{what}: {e}")))
}

/// A work item's inputs or outputs (JSON array of SHA-256).
pub fn shas_of(text: &str, what: &str) -> CloudResult<Vec<String>> {
    serde_json::from_str(text).map_err(|e| CloudError::Task(format!("{what}: {e}")))
}

/// The robot that did an item: its lease holder (the addressee otherwise).
pub fn worker(item: &WorkRow) -> CloudResult<i64> {
    item.lease_owner
        .or(item.robot_id)
        .ok_or_else(|| CloudError::Task(format!("work item {} has no robot", item.id)))
}

/// The output of `kind` a robot attached to a completed item.
pub async fn output_of_kind(
    store: &Store,
    round_id: i64,
    item: &WorkRow,
    kind: ArtifactKind,
) -> CloudResult<String> {
    let robot = worker(item)?;
    for sha in shas_of(&item.outputs_json, "outputs")? {
        if store.robot_artifact_kind(robot, round_id, &sha).await? == Some(i32::from(kind)) {
            return Ok(sha);
        }
    }
    Err(CloudError::Input(format!(
        "robot {robot} completed work item {} without a {} output",
        item.id,
        kind.as_str_name()
    )))
}

/// Each robot's head, discriminator and map bundle, by robot id, from the
/// round's completed UPLOAD_ARTIFACTS items.
pub async fn robot_uploads(
    store: &Store,
    round_id: i64,
    work: &[WorkRow],
) -> CloudResult<Vec<RobotUploads>> {
    let done: Vec<&WorkRow> = work
        .iter()
        .filter(|w| w.kind == WorkKind::UploadArtifacts && w.state == WorkState::Done)
        .collect();
    let mut out = Vec::new();
    for item in done {
        out.push(RobotUploads {
            robot: worker(item)?,
            work_id: item.id,
            head: output_of_kind(store, round_id, item, ArtifactKind::StyleHead).await?,
            discriminator: output_of_kind(store, round_id, item, ArtifactKind::Discriminator)
                .await?,
            map_bundle: output_of_kind(store, round_id, item, ArtifactKind::MapBundle).await?,
        });
    }
    out.sort_by_key(|u| u.robot);
    if out.is_empty() {
        return Err(CloudError::Input(format!(
            "round {round_id} has no completed UPLOAD_ARTIFACTS item"
        )));
    }
    Ok(out)
}

/// The id of the round's first cloud-made artifact of `kind`, if the cloud
/// stored one (a step's outputs, looked up before it recomputes them).
pub async fn stored(
    store: &Store,
    round_id: i64,
    kind: ArtifactKind,
) -> CloudResult<Option<String>> {
    Ok(store
        .cloud_artifacts(round_id, kind)
        .await?
        .into_iter()
        .next()
        .map(|a| a.sha256))
}

/// The round's stored JSON document of `kind` (`what` names it in errors),
/// if the cloud stored one.
pub async fn stored_json<T: serde::de::DeserializeOwned>(
    store: &Store,
    round_id: i64,
    kind: ArtifactKind,
    what: &str,
) -> CloudResult<Option<T>> {
    let Some(sha) = stored(store, round_id, kind).await? else {
        return Ok(None);
    };
    let bytes = blob(store, &sha).await?;
    serde_json::from_slice(&bytes)
        .map(Some)
        .map_err(|e| CloudError::Task(format!("stored {what}: {e}")))
}

/// A stored blob's bytes.
pub async fn blob(store: &Store, sha256: &str) -> CloudResult<Vec<u8>> {
    store
        .read_blob(sha256)
        .await?
        .ok_or_else(|| CloudError::Task(format!("artifact {sha256} has no stored content")))
}

/// A safetensors artifact checked against the network it is loaded into.
pub fn parameters(specs: &TensorSpecs, bytes: &[u8], what: &str) -> CloudResult<ParameterSet> {
    validate_safetensors(specs, bytes).map_err(|e| CloudError::Input(format!("{what}: {e}")))
}

/// Bytes fed to the splitter at a time: members of frames not kept are
/// dropped as they arrive, so only the kept ones are ever copied out.
const SPLIT_PIECE: usize = 1 << 20;

/// Splits a bundle into its index and the members of the frames `keep`
/// chooses from it (in bundle order), checking it has `layers` at
/// `height`×`width` before any member is kept.
fn split(
    bytes: &[u8],
    layers: &[Layer],
    height: u32,
    width: u32,
    what: &str,
    keep: impl FnOnce(&BundleIndex) -> Vec<usize>,
) -> CloudResult<(BundleIndex, Vec<parl_proto::bundle::Member>)> {
    let bad = |e: String| CloudError::Input(format!("{what}: {e}"));
    let mut splitter = BundleSplitter::new();
    let mut keep = Some(keep);
    // Frame index → kept, decided once the index has arrived.
    let mut wanted: Option<Vec<bool>> = None;
    let mut members = Vec::new();
    for piece in bytes.chunks(SPLIT_PIECE) {
        let arrived = splitter.feed(piece).map_err(|e| bad(e.to_string()))?;
        if wanted.is_none()
            && let (Some(index), Some(keep)) = (splitter.index(), keep.take())
        {
            if index.layers != layers {
                return Err(bad(format!(
                    "layers {:?}, expected {layers:?}",
                    index.layers
                )));
            }
            if (index.height, index.width) != (height, width) {
                return Err(bad(format!(
                    "maps are {}x{}, the round is {height}x{width}",
                    index.height, index.width
                )));
            }
            let mut w = vec![false; index.frames.len()];
            for i in keep(index) {
                if let Some(k) = w.get_mut(i) {
                    *k = true;
                }
            }
            wanted = Some(w);
        }
        if let Some(w) = &wanted {
            members.extend(
                arrived
                    .into_iter()
                    .filter(|m| w.get(m.frame).copied().unwrap_or(false)),
            );
        }
    }
    let index = splitter.finish().map_err(|e| bad(e.to_string()))?;
    Ok((index, members))
}

fn png(member: &[u8], frame: usize, what: &str) -> CloudResult<DynamicImage> {
    image::load_from_memory_with_format(member, ImageFormat::Png)
        .map_err(|e| CloudError::Input(format!("{what} frame {frame}: {e}")))
}

/// Decodes a map bundle (semantic + instance layers) at the round's size.
pub fn decode_maps(
    bytes: &[u8],
    height: u32,
    width: u32,
    what: &str,
) -> CloudResult<(BundleIndex, Vec<MapFrame>)> {
    let (index, picked) = decode_picked_maps(bytes, height, width, what, |index| {
        (0..index.frames.len()).collect()
    })?;
    Ok((index, picked.into_iter().map(|(_, m)| m).collect()))
}

/// Decodes only the frames `pick` chooses from a map bundle's index (in
/// bundle order, with their indices): a bundle of many frames costs the
/// cloud the frames it uses, not all of them.
pub fn decode_picked_maps(
    bytes: &[u8],
    height: u32,
    width: u32,
    what: &str,
    pick: impl FnOnce(&BundleIndex) -> Vec<usize>,
) -> CloudResult<(BundleIndex, Vec<(usize, MapFrame)>)> {
    let (index, members) = split(
        bytes,
        &[Layer::Semantic, Layer::Instance],
        height,
        width,
        what,
        pick,
    )?;
    let mut frames = Vec::with_capacity(members.len() / 2);
    for pair in members.chunks(2) {
        let [semantic, instance] = pair else {
            return Err(CloudError::Input(format!(
                "{what}: frame {} is incomplete",
                pair[0].frame
            )));
        };
        let i = semantic.frame;
        if instance.frame != i {
            return Err(CloudError::Input(format!(
                "{what}: frame {i}'s layers are out of order"
            )));
        }
        let DynamicImage::ImageLuma8(semantic) = png(&semantic.png, i, what)? else {
            return Err(CloudError::Input(format!(
                "{what} frame {i}: semantic map is not 8-bit grey"
            )));
        };
        let DynamicImage::ImageLuma16(instance) = png(&instance.png, i, what)? else {
            return Err(CloudError::Input(format!(
                "{what} frame {i}: instance map is not 16-bit grey"
            )));
        };
        frames.push((
            i,
            MapFrame {
                name: index.frames.get(i).cloned().unwrap_or_default(),
                semantic: semantic.into_raw(),
                instances: instance.into_raw().into_iter().map(u32::from).collect(),
            },
        ));
    }
    Ok((index, frames))
}

/// Decodes an image set (one RGB layer) into interleaved RGB8 frames.
pub fn decode_images(
    bytes: &[u8],
    height: u32,
    width: u32,
    what: &str,
) -> CloudResult<Vec<Vec<u8>>> {
    let (_, members) = split(bytes, &[Layer::Image], height, width, what, |index| {
        (0..index.frames.len()).collect()
    })?;
    members
        .iter()
        .enumerate()
        .map(|(i, m)| match png(&m.png, i, what)? {
            DynamicImage::ImageRgb8(rgb) => Ok(rgb.into_raw()),
            other => Err(CloudError::Input(format!(
                "{what} frame {i}: {:?}, need 8-bit RGB",
                other.color()
            ))),
        })
        .collect()
}

fn encode_png(image: DynamicImage) -> CloudResult<Vec<u8>> {
    let mut out = Cursor::new(Vec::new());
    image
        .write_to(&mut out, ImageFormat::Png)
        .map_err(|e| CloudError::Task(format!("encoding PNG: {e}")))?;
    Ok(out.into_inner())
}

fn index(layers: Vec<Layer>, height: u32, width: u32, frames: Vec<String>) -> BundleIndex {
    BundleIndex {
        version: VERSION,
        layers,
        height,
        width,
        frames,
        source: Vec::new(),
        tasks: Vec::new(),
    }
}

/// Writes maps as a map bundle, with per-frame `source` when given.
pub fn encode_maps(
    maps: &[MapFrame],
    source: Vec<FrameSource>,
    height: u32,
    width: u32,
) -> CloudResult<Vec<u8>> {
    let bundle_error = |e: parl_proto::bundle::BundleError| CloudError::Task(e.to_string());
    let mut idx = index(
        vec![Layer::Semantic, Layer::Instance],
        height,
        width,
        maps.iter().map(|m| m.name.clone()).collect(),
    );
    idx.source = source;
    let mut writer = BundleWriter::new(Vec::new(), idx).map_err(bundle_error)?;
    for map in maps {
        let semantic = ImageBuffer::<Luma<u8>, _>::from_raw(width, height, map.semantic.clone())
            .ok_or_else(|| CloudError::Task(format!("map {} has the wrong size", map.name)))?;
        let instance: Vec<u16> = map
            .instances
            .iter()
            .map(|&id| u16::try_from(id).unwrap_or(u16::MAX))
            .collect();
        let instance = ImageBuffer::<Luma<u16>, _>::from_raw(width, height, instance)
            .ok_or_else(|| CloudError::Task(format!("map {} has the wrong size", map.name)))?;
        writer
            .push_frame(&[
                &encode_png(DynamicImage::ImageLuma8(semantic))?,
                &encode_png(DynamicImage::ImageLuma16(instance))?,
            ])
            .map_err(bundle_error)?;
    }
    writer.finish().map_err(bundle_error)
}

/// Writes interleaved RGB8 frames as an image set.
pub fn encode_images(
    frames: &[(String, Vec<u8>)],
    height: u32,
    width: u32,
) -> CloudResult<Vec<u8>> {
    let bundle_error = |e: parl_proto::bundle::BundleError| CloudError::Task(e.to_string());
    let idx = index(
        vec![Layer::Image],
        height,
        width,
        frames.iter().map(|(name, _)| name.clone()).collect(),
    );
    let mut writer = BundleWriter::new(Vec::new(), idx).map_err(bundle_error)?;
    for (name, rgb) in frames {
        let image = ImageBuffer::<Rgb<u8>, _>::from_raw(width, height, rgb.clone())
            .ok_or_else(|| CloudError::Task(format!("image {name} has the wrong size")))?;
        writer
            .push_frame(&[&encode_png(DynamicImage::ImageRgb8(image))?])
            .map_err(bundle_error)?;
    }
    writer.finish().map_err(bundle_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_picked_maps_are_decoded_in_bundle_order() {
        let maps: Vec<MapFrame> = (0..3u8)
            .map(|k| MapFrame {
                name: format!("r1/f{k}"),
                semantic: vec![k, 13, 13, 10],
                instances: vec![0, 13001, 13001, 10],
            })
            .collect();
        let bytes = encode_maps(&maps, Vec::new(), 2, 2).expect("encode");
        let mut seen = 0;
        let (_, picked) = decode_picked_maps(&bytes, 2, 2, "set", |index| {
            seen = index.frames.len();
            vec![2, 0, 2, 7]
        })
        .expect("decode");
        assert_eq!(seen, 3);
        // Out of range picks are skipped, repeats taken once, order restored.
        assert_eq!(picked, vec![(0, maps[0].clone()), (2, maps[2].clone())]);
    }

    #[test]
    fn maps_and_images_round_trip_through_bundles() {
        let map = MapFrame {
            name: "r1/f0".into(),
            semantic: vec![0, 13, 13, 10],
            instances: vec![0, 13001, 13001, 10],
        };
        let source = vec![FrameSource {
            robot: 1,
            map: 0,
            frame: "f0".into(),
            inserted: Vec::new(),
            task: Some("obstacle".into()),
        }];
        let bytes = encode_maps(std::slice::from_ref(&map), source.clone(), 2, 2).expect("encode");
        let (index, maps) = decode_maps(&bytes, 2, 2, "set").expect("decode");
        assert_eq!(maps, vec![map]);
        assert_eq!(index.source, source);
        assert!(matches!(
            decode_maps(&bytes, 4, 4, "set"),
            Err(CloudError::Input(e)) if e.contains("2x2")
        ));
        let rgb = vec![(
            String::from("a"),
            vec![1u8, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12],
        )];
        let bytes = encode_images(&rgb, 2, 2).expect("encode");
        assert_eq!(
            decode_images(&bytes, 2, 2, "set").expect("decode"),
            vec![rgb[0].1.clone()]
        );
    }
}

//! Reading the round's inputs: which artifacts each robot handed in, stored
//! blobs, map bundles and image sets decoded into pixels, and writing
//! bundles back.

use std::io::Cursor;

use image::{DynamicImage, ImageBuffer, ImageFormat, Luma, Rgb};
use parl_dat::checkpoint::{ParameterSet, TensorSpecs, validate_safetensors};
use parl_proto::bundle::{
    BundleIndex, BundleSplitter, BundleWriter, FrameSource, Layer, Member, VERSION,
};
use parl_proto::v1::ArtifactKind;

use crate::domain::{WorkKind, WorkState};

use super::{CloudError, CloudResult};
use crate::store::{BlobChunks, Store, WorkRow};

/// What one robot handed in with its UPLOAD_ARTIFACTS item.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotUploads {
    /// Client id.
    pub robot: i64,
    /// The UPLOAD_ARTIFACTS item.
    pub work_id: i64,
    /// Its style, `None` for a robot that trains no generator.
    pub style: Option<RobotStyle>,
    /// Its MAP_BUNDLE.
    pub map_bundle: String,
}

/// A robot's visual style: what the cloud paints maps with and filters the
/// paintings by.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotStyle {
    /// Its STYLE_HEAD H_j.
    pub head: String,
    /// Its DISCRIMINATOR D_j.
    pub discriminator: String,
    /// Its DATASET_STATS, which may carry its quality filter.
    pub dataset_stats: Option<String>,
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
    optional_output_of_kind(store, round_id, item, kind)
        .await?
        .ok_or_else(|| missing_output(item, kind))
}

/// The output of `kind` a robot attached to a completed item, if it attached one.
pub async fn optional_output_of_kind(
    store: &Store,
    round_id: i64,
    item: &WorkRow,
    kind: ArtifactKind,
) -> CloudResult<Option<String>> {
    let robot = worker(item)?;
    for sha in shas_of(&item.outputs_json, "outputs")? {
        if store.robot_artifact_kind(robot, round_id, &sha).await? == Some(i32::from(kind)) {
            return Ok(Some(sha));
        }
    }
    Ok(None)
}

fn missing_output(item: &WorkRow, kind: ArtifactKind) -> CloudError {
    let robot = worker(item).map_or_else(|_| "?".to_owned(), |r| r.to_string());
    CloudError::Input(format!(
        "robot {robot} completed work item {} without a {} output",
        item.id,
        kind.as_str_name()
    ))
}

/// A robot's style from its UPLOAD_ARTIFACTS outputs: a STYLE_HEAD and a
/// DISCRIMINATOR, or neither (a robot that trains no generator, docs/round.md).
async fn style_of(store: &Store, round_id: i64, item: &WorkRow) -> CloudResult<Option<RobotStyle>> {
    let head = optional_output_of_kind(store, round_id, item, ArtifactKind::StyleHead).await?;
    let discriminator =
        optional_output_of_kind(store, round_id, item, ArtifactKind::Discriminator).await?;
    match (head, discriminator) {
        (Some(head), Some(discriminator)) => Ok(Some(RobotStyle {
            head,
            discriminator,
            dataset_stats: optional_output_of_kind(
                store,
                round_id,
                item,
                ArtifactKind::DatasetStats,
            )
            .await?,
        })),
        (None, None) => Ok(None),
        (Some(_), None) => Err(missing_output(item, ArtifactKind::Discriminator)),
        (None, Some(_)) => Err(missing_output(item, ArtifactKind::StyleHead)),
    }
}

/// Each robot's style and map bundle, by robot id, from the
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
            style: style_of(store, round_id, item).await?,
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

fn not_stored(sha256: &str) -> CloudError {
    CloudError::Task(format!("artifact {sha256} has no stored content"))
}

/// A stored blob's bytes.
pub async fn blob(store: &Store, sha256: &str) -> CloudResult<Vec<u8>> {
    store
        .read_blob(sha256)
        .await?
        .ok_or_else(|| not_stored(sha256))
}

/// A stored blob, to be read a chunk at a time.
async fn blob_chunks<'s>(store: &'s Store, sha256: &str) -> CloudResult<BlobChunks<'s>> {
    store
        .blob_chunks(sha256)
        .await?
        .ok_or_else(|| not_stored(sha256))
}

/// A safetensors artifact checked against the network it is loaded into.
pub fn parameters(specs: &TensorSpecs, bytes: &[u8], what: &str) -> CloudResult<ParameterSet> {
    validate_safetensors(specs, bytes).map_err(|e| CloudError::Input(format!("{what}: {e}")))
}

/// Bytes fed to the splitter at a time: members of frames not kept are
/// dropped as they arrive, so only the kept ones are ever copied out.
const SPLIT_PIECE: usize = 1 << 20;

/// The frames picked from a bundle, still PNG-encoded, with its index.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PickedFrames {
    /// The bundle's index.
    pub index: BundleIndex,
    /// The members of the picked frames, in bundle order.
    pub members: Vec<Member>,
}

/// Cuts the members of the frames `keep` chooses out of a bundle fed in
/// pieces, checking it has `layers` at `height`×`width` before any member
/// is kept. Holds the kept members and one member in progress, never the
/// bundle.
struct Picker<'a, K> {
    layers: &'a [Layer],
    height: u32,
    width: u32,
    what: &'a str,
    splitter: BundleSplitter,
    keep: Option<K>,
    /// Frame index → kept, decided once the index has arrived.
    wanted: Option<Vec<bool>>,
    members: Vec<Member>,
}

impl<'a, K: FnOnce(&BundleIndex) -> Vec<usize>> Picker<'a, K> {
    fn new(layers: &'a [Layer], height: u32, width: u32, what: &'a str, keep: K) -> Self {
        Self {
            layers,
            height,
            width,
            what,
            splitter: BundleSplitter::new(),
            keep: Some(keep),
            wanted: None,
            members: Vec::new(),
        }
    }

    fn bad(&self, e: impl std::fmt::Display) -> CloudError {
        CloudError::Input(format!("{}: {e}", self.what))
    }

    fn feed(&mut self, piece: &[u8]) -> CloudResult<()> {
        let arrived = self.splitter.feed(piece).map_err(|e| self.bad(e))?;
        if self.wanted.is_none()
            && let Some(index) = self.splitter.index()
            && let Some(keep) = self.keep.take()
        {
            if index.layers != self.layers {
                return Err(self.bad(format!(
                    "layers {:?}, expected {:?}",
                    index.layers, self.layers
                )));
            }
            if (index.height, index.width) != (self.height, self.width) {
                return Err(self.bad(format!(
                    "maps are {}x{}, the round is {}x{}",
                    index.height, index.width, self.height, self.width
                )));
            }
            let mut wanted = vec![false; index.frames.len()];
            for i in keep(index) {
                if let Some(k) = wanted.get_mut(i) {
                    *k = true;
                }
            }
            self.wanted = Some(wanted);
        }
        if let Some(wanted) = &self.wanted {
            self.members.extend(
                arrived
                    .into_iter()
                    .filter(|m| wanted.get(m.frame).copied().unwrap_or(false)),
            );
        }
        Ok(())
    }

    fn finish(self) -> CloudResult<PickedFrames> {
        let what = self.what;
        let index = self
            .splitter
            .finish()
            .map_err(|e| CloudError::Input(format!("{what}: {e}")))?;
        Ok(PickedFrames {
            index,
            members: self.members,
        })
    }
}

/// The layers of a map bundle, in member order.
const MAP_LAYERS: [Layer; 2] = [Layer::Semantic, Layer::Instance];

/// [`Picker`] over a bundle in memory.
fn split(
    bytes: &[u8],
    layers: &[Layer],
    height: u32,
    width: u32,
    what: &str,
    keep: impl FnOnce(&BundleIndex) -> Vec<usize>,
) -> CloudResult<PickedFrames> {
    let mut picker = Picker::new(layers, height, width, what, keep);
    for piece in bytes.chunks(SPLIT_PIECE) {
        picker.feed(piece)?;
    }
    picker.finish()
}

/// The frames `pick` chooses from a stored map bundle (semantic + instance
/// layers at the round's size), read a chunk at a time: a robot's bundle of
/// many frames costs the cloud the frames it uses, in memory as in
/// decoding, not the bundle.
pub async fn pick_stored_maps(
    store: &Store,
    sha256: &str,
    height: u32,
    width: u32,
    what: &str,
    pick: impl FnOnce(&BundleIndex) -> Vec<usize>,
) -> CloudResult<PickedFrames> {
    let mut chunks = blob_chunks(store, sha256).await?;
    let mut picker = Picker::new(&MAP_LAYERS, height, width, what, pick);
    while let Some(chunk) = chunks.next().await? {
        picker.feed(&chunk)?;
    }
    picker.finish()
}

/// A stored bundle's index, read from its first chunks only (the bundle
/// was checked whole when it was uploaded).
pub async fn stored_bundle_index(
    store: &Store,
    sha256: &str,
    what: &str,
) -> CloudResult<BundleIndex> {
    let mut chunks = blob_chunks(store, sha256).await?;
    let mut splitter = BundleSplitter::new();
    while let Some(chunk) = chunks.next().await? {
        splitter
            .feed(&chunk)
            .map_err(|e| CloudError::Task(format!("stored {what}: {e}")))?;
        if let Some(index) = splitter.index() {
            return Ok(index.clone());
        }
    }
    Err(CloudError::Task(format!(
        "stored {what} ends before its index"
    )))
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
    let picked = pick_maps(bytes, height, width, what, pick)?;
    let frames = decode_map_members(&picked, what)?;
    Ok((picked.index, frames))
}

/// The frames `pick` chooses from a map bundle in memory, still encoded.
pub fn pick_maps(
    bytes: &[u8],
    height: u32,
    width: u32,
    what: &str,
    pick: impl FnOnce(&BundleIndex) -> Vec<usize>,
) -> CloudResult<PickedFrames> {
    split(bytes, &MAP_LAYERS, height, width, what, pick)
}

/// Decodes picked map frames (semantic + instance members in pairs) with
/// their indices in the bundle.
pub fn decode_map_members(
    picked: &PickedFrames,
    what: &str,
) -> CloudResult<Vec<(usize, MapFrame)>> {
    let (index, members) = (&picked.index, &picked.members);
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
    Ok(frames)
}

/// Decodes an image set (one RGB layer) into interleaved RGB8 frames.
pub fn decode_images(
    bytes: &[u8],
    height: u32,
    width: u32,
    what: &str,
) -> CloudResult<Vec<Vec<u8>>> {
    let picked = split(bytes, &[Layer::Image], height, width, what, |index| {
        (0..index.frames.len()).collect()
    })?;
    picked
        .members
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
        MAP_LAYERS.to_vec(),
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

    #[tokio::test]
    async fn a_stored_bundle_is_picked_a_chunk_at_a_time_as_in_memory() {
        use rand::{Rng, SeedableRng};
        // Noise frames so the bundle spans several store chunks (1 MiB each).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (h, w) = (96u32, 96u32);
        let maps: Vec<MapFrame> = (0..120)
            .map(|k| MapFrame {
                name: format!("r1/f{k}"),
                semantic: (0..h * w).map(|_| rng.random_range(0..19)).collect(),
                instances: (0..h * w).map(|_| rng.random_range(0..30_000)).collect(),
            })
            .collect();
        let bytes = encode_maps(&maps, Vec::new(), h, w).expect("encode");
        assert!(bytes.len() > 2 << 20, "{} bytes", bytes.len());
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(&dir.path().join("db"), 2).await.expect("open");
        let round = store
            .insert_round(crate::domain::Stage::Augmenting, "{}")
            .await
            .expect("round");
        let rows = store
            .store_cloud_artifacts(round.id, &[(ArtifactKind::AugmentedMapSet, &bytes)])
            .await
            .expect("store");
        let sha = &rows[0].sha256;
        let pick = |index: &BundleIndex| vec![119, 3, index.frames.len()];
        let stored = pick_stored_maps(&store, sha, h, w, "set", pick)
            .await
            .expect("stored pick");
        assert_eq!(stored, pick_maps(&bytes, h, w, "set", pick).expect("pick"));
        assert_eq!(stored.members.len(), 4);
        let decoded = decode_map_members(&stored, "set").expect("decode");
        assert_eq!(
            decoded,
            vec![(3, maps[3].clone()), (119, maps[119].clone())]
        );
        let index = stored_bundle_index(&store, sha, "set")
            .await
            .expect("index");
        assert_eq!(index, stored.index);
        assert!(matches!(
            pick_stored_maps(&store, sha, 64, 64, "set", pick).await,
            Err(CloudError::Input(e)) if e.contains("96x96")
        ));
        assert!(matches!(
            pick_stored_maps(&store, &"0".repeat(64), h, w, "set", pick).await,
            Err(CloudError::Task(e)) if e.contains("no stored content")
        ));
        store.close().await;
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

//! Small deterministic test content: bytes, PNGs, image sets, map bundles.

use std::io::Cursor;

use image::{DynamicImage, GrayImage, ImageBuffer, ImageFormat, Luma, Rgb};
use parl_proto::bundle::{BundleIndex, BundleWriter, Layer, VERSION};
use sha2::{Digest, Sha256};

/// Lowercase hex SHA-256: an artifact's id.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// A valid safetensors file holding F32 tensors of these shapes (zeros),
/// laid out in the order given; the header is compact JSON with its keys
/// sorted, as `serde_json` writes a map.
pub fn safetensors(tensors: &[(&str, &[u64])]) -> Vec<u8> {
    let mut entries = Vec::with_capacity(tensors.len());
    let mut at = 0u64;
    for (name, shape) in tensors {
        let n = shape.iter().product::<u64>() * 4;
        let dims: Vec<String> = shape.iter().map(u64::to_string).collect();
        entries.push((
            *name,
            format!(
                r#""{name}":{{"data_offsets":[{at},{}],"dtype":"F32","shape":[{}]}}"#,
                at + n,
                dims.join(",")
            ),
        ));
        at += n;
    }
    entries.sort_by_key(|(name, _)| *name);
    let body: Vec<String> = entries.into_iter().map(|(_, entry)| entry).collect();
    let json = format!("{{{}}}", body.join(","));
    let mut bytes = (json.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(json.as_bytes());
    bytes.resize(bytes.len() + at as usize, 0);
    bytes
}

/// Deterministic pseudo-random bytes (xorshift), different per `seed`.
pub fn random_bytes(len: usize, seed: u64) -> Vec<u8> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

/// `image` encoded as PNG.
pub fn png(image: DynamicImage) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    image.write_to(&mut out, ImageFormat::Png).expect("png");
    out.into_inner()
}

/// A cloud-made image set (one `image` layer) of `frames` 2 × 2 RGB frames
/// named `f0`, `f1`, …: the input of a LABEL task.
pub fn image_set(frames: usize) -> Vec<u8> {
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Image],
        height: 2,
        width: 2,
        frames: (0..frames).map(|i| format!("f{i}")).collect(),
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index).expect("writer");
    let frame = png(DynamicImage::ImageRgb8(ImageBuffer::from_pixel(
        2,
        2,
        Rgb([1u8, 2, 3]),
    )));
    for _ in 0..frames {
        writer.push_frame(&[&frame]).expect("frame");
    }
    writer.finish().expect("finish")
}

/// A map's two layers: semantic class ids and instance ids.
pub type MapLayers = (GrayImage, ImageBuffer<Luma<u16>, Vec<u16>>);

/// A MAP_BUNDLE of `height` × `width` frames `frame0000`, `frame0001`, …,
/// one per map in `maps` (semantic and instance PNGs).
pub fn map_bundle_of(height: u32, width: u32, maps: Vec<MapLayers>) -> Vec<u8> {
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Semantic, Layer::Instance],
        height,
        width,
        frames: (0..maps.len()).map(|i| format!("frame{i:04}")).collect(),
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index).expect("writer");
    for (semantic, instance) in maps {
        writer
            .push_frame(&[
                &png(DynamicImage::ImageLuma8(semantic)),
                &png(DynamicImage::ImageLuma16(instance)),
            ])
            .expect("frame");
    }
    writer.finish().expect("finish")
}

//! Map bundles and image sets: PNG members decoded and checked one at a time
//! (see `parl_proto::bundle` for the container).
//!
//! Semantic maps are 8-bit grey PNGs of class ids; instance maps are 16-bit
//! grey PNGs in Cityscapes encoding (`class_id * 1000 + k` on thing pixels,
//! below 1000 elsewhere), and a thing pixel's class must be the semantic
//! map's class at that pixel; generated images are 8-bit RGB PNGs. Every
//! member has the index's height and width.

use std::io::Cursor;

use image::codecs::png::PngDecoder;
use image::{ColorType, DynamicImage, GrayImage, ImageDecoder, Limits};
use parl_proto::bundle::{BundleIndex, BundleSplitter, Layer, Member};
use serde::Deserialize;

use super::ValidationError;

/// The class ids a semantic map may hold.
///
/// Default: Cityscapes train ids 0–18, the world's extra id 19 (lane
/// marking, see `parl-sim`'s class table) and 255 (ignore). Configure a
/// different set as a list, e.g. `class_ids = [0, 1, 2, 255]`.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(from = "Vec<u8>")]
pub struct ClassIds {
    valid: Box<[bool; 256]>,
}

impl From<Vec<u8>> for ClassIds {
    fn from(ids: Vec<u8>) -> Self {
        let mut valid = Box::new([false; 256]);
        for id in ids {
            valid[id as usize] = true;
        }
        Self { valid }
    }
}

impl Default for ClassIds {
    fn default() -> Self {
        Self::from((0..=19).chain([255]).collect::<Vec<u8>>())
    }
}

impl ClassIds {
    /// Whether `id` may appear in a semantic map.
    pub fn contains(&self, id: u8) -> bool {
        self.valid[id as usize]
    }
}

/// The ignore id: valid in semantic maps, never the class of an instance.
const IGNORE: u8 = 255;

/// Largest frame a bundle may declare, pixels (4096 × 4096). A PNG of a few
/// bytes can claim any size, so the index's size bounds what decoding one
/// member may allocate: at most this many pixels × 3 bytes (RGB8).
pub const MAX_FRAME_PIXELS: u64 = 4096 * 4096;

/// What a bundle's index may declare: checked before any member is
/// decoded, so a small upload cannot make the cloud decode more frames than
/// a round uses, or frames of another size.
#[derive(Debug, Clone, Copy)]
pub struct BundleLimits {
    /// Frames the index may name.
    pub max_frames: usize,
    /// (height, width) every frame must have: the round's (`None` outside a
    /// round: any size up to [`MAX_FRAME_PIXELS`]).
    pub frame_size: Option<(u32, u32)>,
}

/// Validates a bundle fed in pieces.
#[derive(Debug)]
pub struct BundleValidator {
    splitter: BundleSplitter,
    expected_layers: Vec<Layer>,
    class_ids: ClassIds,
    limits: BundleLimits,
    /// The current frame's semantic map, kept until its instance map arrives.
    semantic: Option<GrayImage>,
}

impl BundleValidator {
    /// Semantic + instance map bundles.
    pub fn maps(class_ids: ClassIds, limits: BundleLimits) -> Self {
        Self {
            splitter: BundleSplitter::new(),
            expected_layers: vec![Layer::Semantic, Layer::Instance],
            class_ids,
            limits,
            semantic: None,
        }
    }

    /// RGB image sets.
    pub fn images(limits: BundleLimits) -> Self {
        Self {
            splitter: BundleSplitter::new(),
            expected_layers: vec![Layer::Image],
            class_ids: ClassIds::default(),
            limits,
            semantic: None,
        }
    }

    /// Checks the next bytes.
    pub fn feed(&mut self, bytes: &[u8]) -> Result<(), ValidationError> {
        let had_index = self.splitter.index().is_some();
        let members = self.splitter.feed(bytes)?;
        if !had_index && let Some(index) = self.splitter.index() {
            if index.layers != self.expected_layers {
                return Err(ValidationError::Bundle(
                    parl_proto::bundle::BundleError::BadIndex(format!(
                        "layers {:?}, this kind needs {:?}",
                        index.layers, self.expected_layers
                    )),
                ));
            }
            let bad = |problem: String| {
                ValidationError::Bundle(parl_proto::bundle::BundleError::BadIndex(problem))
            };
            let pixels = u64::from(index.height) * u64::from(index.width);
            if pixels > MAX_FRAME_PIXELS {
                return Err(bad(format!(
                    "frames of {}x{} pixels exceed {MAX_FRAME_PIXELS} pixels",
                    index.height, index.width
                )));
            }
            if index.frames.len() > self.limits.max_frames {
                return Err(bad(format!(
                    "{} frames exceed the limit of {} per bundle",
                    index.frames.len(),
                    self.limits.max_frames
                )));
            }
            if let Some((h, w)) = self.limits.frame_size
                && (index.height, index.width) != (h, w)
            {
                return Err(bad(format!(
                    "frames of {}x{} (width x height), the round's are {w}x{h}",
                    index.width, index.height
                )));
            }
        }
        for member in members {
            self.check_member(member)?;
        }
        Ok(())
    }

    /// Checks the bundle is complete.
    pub fn finish(self) -> Result<(), ValidationError> {
        self.splitter.finish()?;
        Ok(())
    }

    fn check_member(&mut self, member: Member) -> Result<(), ValidationError> {
        let index = self
            .splitter
            .index()
            .cloned()
            .ok_or_else(|| map_error(&member, "member before index".into()))?;
        let image = decode(&member, &index)?;
        match member.layer {
            Layer::Semantic => {
                let DynamicImage::ImageLuma8(map) = image else {
                    return Err(map_error(
                        &member,
                        format!("{:?} PNG, need 8-bit grey", image.color()),
                    ));
                };
                if let Some((i, id)) = map
                    .as_raw()
                    .iter()
                    .enumerate()
                    .find(|(_, id)| !self.class_ids.contains(**id))
                {
                    return Err(map_error(
                        &member,
                        format!("invalid class id {id} at pixel {}", pixel(i, index.width)),
                    ));
                }
                self.semantic = Some(map);
            }
            Layer::Instance => {
                let DynamicImage::ImageLuma16(map) = image else {
                    return Err(map_error(
                        &member,
                        format!("{:?} PNG, need 16-bit grey", image.color()),
                    ));
                };
                let semantic = self
                    .semantic
                    .take()
                    .ok_or_else(|| map_error(&member, "no semantic map".into()))?;
                for (i, (&value, &class)) in map.as_raw().iter().zip(semantic.as_raw()).enumerate()
                {
                    if value < 1000 {
                        continue;
                    }
                    let instance_class = value / 1000;
                    if instance_class >= IGNORE as u16 || instance_class as u8 != class {
                        return Err(map_error(
                            &member,
                            format!(
                                "instance value {value} (class {instance_class}) at pixel {} where the semantic map has class {class}",
                                pixel(i, index.width)
                            ),
                        ));
                    }
                }
            }
            Layer::Image => {
                if !matches!(image, DynamicImage::ImageRgb8(_)) {
                    return Err(map_error(
                        &member,
                        format!("{:?} PNG, need 8-bit RGB", image.color()),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The PNG colour type each layer must have.
fn layer_color(layer: Layer) -> (ColorType, &'static str) {
    match layer {
        Layer::Semantic => (ColorType::L8, "8-bit grey"),
        Layer::Instance => (ColorType::L16, "16-bit grey"),
        Layer::Image => (ColorType::Rgb8, "8-bit RGB"),
    }
}

/// The longest PNG a frame of `width` × `height` pixels of
/// `bytes_per_pixel` needs: its filtered rows (one filter byte each) stored
/// uncompressed, plus a generous 1/64 and 4 KiB for zlib blocks, chunk
/// headers and ancillary chunks. Longer members are padding; refusing them
/// keeps a bundle's size proportional to its frames.
fn max_png_bytes(width: u32, height: u32, bytes_per_pixel: u8) -> u64 {
    let raw = u64::from(height) * (1 + u64::from(width) * u64::from(bytes_per_pixel));
    raw + raw / 64 + 4096
}

/// Decodes one member after checking, from the PNG header alone, that its
/// size and colour type are the ones the index and layer call for: the
/// pixel buffer is allocated only for a PNG of the right shape, and never
/// larger than the index's frame at the layer's pixel size.
fn decode(member: &Member, index: &BundleIndex) -> Result<DynamicImage, ValidationError> {
    let (color, color_name) = layer_color(member.layer);
    let most = max_png_bytes(index.width, index.height, color.bytes_per_pixel());
    if member.png.len() as u64 > most {
        return Err(map_error(
            member,
            format!(
                "{} bytes of PNG for a {}x{} frame, at most {most}",
                member.png.len(),
                index.width,
                index.height
            ),
        ));
    }
    let not_png = |e: image::ImageError| {
        map_error(
            member,
            format!("not a {}x{} PNG: {e}", index.width, index.height),
        )
    };
    let mut limits = Limits::default();
    limits.max_image_width = Some(index.width);
    limits.max_image_height = Some(index.height);
    limits.max_alloc = Some(
        u64::from(index.width) * u64::from(index.height) * u64::from(color.bytes_per_pixel())
            + (1 << 20),
    );
    let decoder =
        PngDecoder::with_limits(Cursor::new(member.png.as_slice()), limits).map_err(not_png)?;
    let (width, height) = decoder.dimensions();
    if (width, height) != (index.width, index.height) {
        return Err(map_error(
            member,
            format!(
                "{width}x{height} PNG, index says {}x{}",
                index.width, index.height
            ),
        ));
    }
    if decoder.color_type() != color {
        return Err(map_error(
            member,
            format!("{:?} PNG, need {color_name}", decoder.color_type()),
        ));
    }
    DynamicImage::from_decoder(decoder).map_err(not_png)
}

fn pixel(i: usize, width: u32) -> String {
    format!("(x {}, y {})", i % width as usize, i / width as usize)
}

fn map_error(member: &Member, problem: String) -> ValidationError {
    let layer = match member.layer {
        Layer::Semantic => "semantic",
        Layer::Instance => "instance",
        Layer::Image => "image",
    };
    ValidationError::Map {
        frame: member.frame,
        layer,
        problem,
    }
}

#[cfg(test)]
mod tests {
    use image::{ImageBuffer, ImageFormat, Luma, Rgb};
    use parl_proto::bundle::{BundleWriter, VERSION};

    use super::*;

    fn png(image: DynamicImage) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        image.write_to(&mut out, ImageFormat::Png).expect("png");
        out.into_inner()
    }

    fn bundle(semantic: &[u8], instance: &[u16]) -> Vec<u8> {
        let index = BundleIndex {
            version: VERSION,
            layers: vec![Layer::Semantic, Layer::Instance],
            height: 1,
            width: semantic.len() as u32,
            frames: vec!["f0".into()],
            source: Vec::new(),
            tasks: Vec::new(),
        };
        let w = semantic.len() as u32;
        let sem = ImageBuffer::<Luma<u8>, _>::from_raw(w, 1, semantic.to_vec()).expect("sem");
        let ins = ImageBuffer::<Luma<u16>, _>::from_raw(w, 1, instance.to_vec()).expect("ins");
        let mut writer = BundleWriter::new(Vec::new(), index).expect("writer");
        writer
            .push_frame(&[
                &png(DynamicImage::ImageLuma8(sem)),
                &png(DynamicImage::ImageLuma16(ins)),
            ])
            .expect("frame");
        writer.finish().expect("finish")
    }

    const ANY: BundleLimits = BundleLimits {
        max_frames: 10,
        frame_size: None,
    };

    fn check(bytes: &[u8]) -> Result<(), ValidationError> {
        check_with(bytes, ANY)
    }

    fn check_with(bytes: &[u8], limits: BundleLimits) -> Result<(), ValidationError> {
        let mut v = BundleValidator::maps(ClassIds::default(), limits);
        for chunk in bytes.chunks(13) {
            v.feed(chunk)?;
        }
        v.finish()
    }

    #[test]
    fn accepts_consistent_maps() {
        check(&bundle(&[0, 13, 13, 255], &[0, 13001, 13002, 255])).expect("valid");
    }

    /// The index alone decides: too many frames, or frames of another size
    /// than the round's, are refused before a member is decoded (the members
    /// here would be valid).
    #[test]
    fn the_index_is_held_to_the_frame_limit_and_the_rounds_size() {
        let one = bundle(&[0, 13], &[0, 13001]);
        check_with(
            &one,
            BundleLimits {
                max_frames: 1,
                frame_size: Some((1, 2)),
            },
        )
        .expect("within the limits");
        let err = check_with(
            &one,
            BundleLimits {
                max_frames: 0,
                frame_size: None,
            },
        )
        .expect_err("over the frame limit");
        assert!(
            err.to_string().contains("1 frames exceed the limit of 0"),
            "{err}"
        );
        let err = check_with(
            &one,
            BundleLimits {
                max_frames: 1,
                frame_size: Some((2, 1)),
            },
        )
        .expect_err("another size");
        assert!(err.to_string().contains("the round's are 1x2"), "{err}");
    }

    /// A member padded far past what its frame can need is refused even
    /// though it decodes (the padding sits in an ancillary chunk).
    #[test]
    fn padded_members_are_refused() {
        let mut padded = png(DynamicImage::ImageLuma8(ImageBuffer::from_pixel(
            2,
            1,
            Luma([0u8]),
        )));
        let filler = vec![0u8; 8192];
        // A private ancillary chunk ("paRl") after the IHDR (8 + 25 bytes).
        let mut chunk = (filler.len() as u32).to_be_bytes().to_vec();
        chunk.extend_from_slice(b"paRl");
        chunk.extend_from_slice(&filler);
        let crc = chunk[4..].iter().fold(!0u32, |mut c, &b| {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 == 1 {
                    (c >> 1) ^ 0xedb8_8320
                } else {
                    c >> 1
                };
            }
            c
        }) ^ !0;
        chunk.extend_from_slice(&crc.to_be_bytes());
        padded.splice(33..33, chunk);
        assert!(
            image::load_from_memory(&padded).is_ok(),
            "still a valid PNG"
        );
        let index = BundleIndex {
            version: VERSION,
            layers: vec![Layer::Semantic, Layer::Instance],
            height: 1,
            width: 2,
            frames: vec!["f0".into()],
            source: Vec::new(),
            tasks: Vec::new(),
        };
        let ins = png(DynamicImage::ImageLuma16(ImageBuffer::from_pixel(
            2,
            1,
            Luma([0u16]),
        )));
        let mut writer = BundleWriter::new(Vec::new(), index).expect("writer");
        writer.push_frame(&[&padded, &ins]).expect("frame");
        let err = check(&writer.finish().expect("finish")).expect_err("padded");
        assert!(
            err.to_string().contains("bytes of PNG for a 2x1 frame"),
            "{err}"
        );
    }

    #[test]
    fn rejects_bad_class_ids_and_inconsistent_instances() {
        assert!(matches!(
            check(&bundle(&[0, 42], &[0, 0])),
            Err(ValidationError::Map {
                layer: "semantic",
                ..
            })
        ));
        assert!(matches!(
            check(&bundle(&[0, 13], &[0, 11001])),
            Err(ValidationError::Map {
                layer: "instance",
                ..
            })
        ));
    }

    #[test]
    fn rejects_wrong_pixel_formats() {
        let index = BundleIndex {
            version: VERSION,
            layers: vec![Layer::Image],
            height: 1,
            width: 1,
            frames: vec!["f".into()],
            source: Vec::new(),
            tasks: Vec::new(),
        };
        let grey = png(DynamicImage::ImageLuma8(ImageBuffer::from_pixel(
            1,
            1,
            Luma([0u8]),
        )));
        let rgb = png(DynamicImage::ImageRgb8(ImageBuffer::from_pixel(
            1,
            1,
            Rgb([1u8, 2, 3]),
        )));
        for (member, ok) in [(grey, false), (rgb, true)] {
            let mut writer = BundleWriter::new(Vec::new(), index.clone()).expect("writer");
            writer.push_frame(&[&member]).expect("frame");
            let bytes = writer.finish().expect("finish");
            let mut v = BundleValidator::images(ANY);
            let result = v.feed(&bytes).and_then(|()| v.finish());
            assert_eq!(result.is_ok(), ok);
        }
    }
}

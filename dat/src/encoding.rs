//! Encoders from plain maps and frames to the tensors the networks take.
//!
//! Pix2PixHD's generator input is the one-hot semantic map plus one instance-edge channel,
//! where a pixel is an edge if its instance id differs from any 4-neighbour's. Images are
//! f32 (3, h, w) in [−1, 1] everywhere in this crate (the generator's tanh range).

use candle_core::{Device, Tensor};

use crate::error::{Error, Result};

/// Semantic pixels with this value are "ignore" (Cityscapes' 255): all-zero one-hot.
pub const IGNORE: u8 = 255;

fn check_len(
    what: &'static str,
    got: usize,
    height: usize,
    width: usize,
    per_px: usize,
) -> Result<()> {
    let expected = height * width * per_px;
    if got != expected {
        return Err(Error::MapSize {
            what,
            height,
            width,
            expected,
            got,
        });
    }
    Ok(())
}

/// One-hot encoding (num_classes, h, w) of a row-major semantic map of class ids.
pub fn one_hot(
    labels: &[u8],
    height: usize,
    width: usize,
    num_classes: usize,
    device: &Device,
) -> Result<Tensor> {
    check_len("semantic map", labels.len(), height, width, 1)?;
    let plane = height * width;
    let mut data = vec![0f32; num_classes * plane];
    for (i, &c) in labels.iter().enumerate() {
        if c == IGNORE {
            continue;
        }
        if c as usize >= num_classes {
            return Err(Error::ClassOutOfRange {
                index: i,
                class: c,
                num_classes,
            });
        }
        data[c as usize * plane + i] = 1.;
    }
    Ok(Tensor::from_vec(
        data,
        (num_classes, height, width),
        device,
    )?)
}

/// 1 where a pixel's instance id differs from any 4-neighbour's, else 0 (row-major).
pub fn instance_edges<T: Copy + PartialEq>(
    instances: &[T],
    height: usize,
    width: usize,
) -> Result<Vec<f32>> {
    check_len("instance map", instances.len(), height, width, 1)?;
    let mut edges = vec![0f32; height * width];
    for y in 0..height {
        for x in 0..width {
            let id = instances[y * width + x];
            let differs = |yy: usize, xx: usize| instances[yy * width + xx] != id;
            let edge = (y > 0 && differs(y - 1, x))
                || (y + 1 < height && differs(y + 1, x))
                || (x > 0 && differs(y, x - 1))
                || (x + 1 < width && differs(y, x + 1));
            if edge {
                edges[y * width + x] = 1.;
            }
        }
    }
    Ok(edges)
}

/// The generator's (and conditional discriminator's) input for one map:
/// (num_classes + 1, h, w) = one-hot ⧺ instance edges.
pub fn generator_input<T: Copy + PartialEq>(
    labels: &[u8],
    instances: &[T],
    height: usize,
    width: usize,
    num_classes: usize,
    device: &Device,
) -> Result<Tensor> {
    let onehot = one_hot(labels, height, width, num_classes, device)?;
    let edges = Tensor::from_vec(
        instance_edges(instances, height, width)?,
        (1, height, width),
        device,
    )?;
    Ok(Tensor::cat(&[&onehot, &edges], 0)?)
}

/// A batch (b, num_classes + 1, h, w) of [`generator_input`]s.
pub fn generator_input_batch<T: Copy + PartialEq>(
    maps: &[(&[u8], &[T])],
    height: usize,
    width: usize,
    num_classes: usize,
    device: &Device,
) -> Result<Tensor> {
    let items = maps
        .iter()
        .map(|(l, i)| generator_input(l, i, height, width, num_classes, device))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::stack(&items, 0)?)
}

/// An interleaved RGB8 frame (h·w·3 bytes) as a (3, h, w) tensor in [−1, 1].
pub fn image_from_rgb8(rgb: &[u8], height: usize, width: usize, device: &Device) -> Result<Tensor> {
    check_len("RGB frame", rgb.len(), height, width, 3)?;
    Ok(Tensor::from_vec(
        planar_from_rgb8(rgb),
        (3, height, width),
        device,
    )?)
}

/// An interleaved RGB8 frame as planar (3, h, w) values in [−1, 1]
/// (`pixel / 127.5 − 1`, the mapping every model input goes through).
pub fn planar_from_rgb8(rgb: &[u8]) -> Vec<f32> {
    let mut out = vec![0f32; rgb.len()];
    let plane = rgb.len() / 3;
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for (k, &v) in px.iter().enumerate() {
            out[k * plane + i] = f32::from(v) / 127.5 - 1.;
        }
    }
    out
}

/// A (3, h, w) tensor in [−1, 1] as an interleaved RGB8 frame (values clamped).
pub fn image_to_rgb8(image: &Tensor) -> Result<Vec<u8>> {
    let hwc = image.permute((1, 2, 0))?.flatten_all()?.to_vec1::<f32>()?;
    Ok(hwc
        .iter()
        .map(|v| ((v.clamp(-1., 1.) + 1.) * 127.5).round() as u8)
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb8_frames_map_to_planar_values_in_minus_one_to_one() {
        let planar = planar_from_rgb8(&[0, 255, 51, 255, 0, 102]);
        assert_eq!(
            planar,
            vec![-1., 1., 1., -1., 51. / 127.5 - 1., 102. / 127.5 - 1.]
        );
    }

    #[test]
    fn one_hot_marks_one_channel_per_pixel_and_ignores_255() -> anyhow::Result<()> {
        let t = one_hot(&[0, 2, 255, 1], 2, 2, 3, &Device::Cpu)?;
        assert_eq!(
            t.flatten_all()?.to_vec1::<f32>()?,
            vec![
                1., 0., 0., 0., /* c1 */ 0., 0., 0., 1., /* c2 */ 0., 1., 0., 0.
            ]
        );
        assert!(matches!(
            one_hot(&[0, 3, 0, 0], 2, 2, 3, &Device::Cpu),
            Err(Error::ClassOutOfRange {
                index: 1,
                class: 3,
                ..
            })
        ));
        assert!(matches!(
            one_hot(&[0, 1], 2, 2, 3, &Device::Cpu),
            Err(Error::MapSize {
                expected: 4,
                got: 2,
                ..
            })
        ));
        Ok(())
    }

    #[test]
    fn edges_are_pixels_with_a_different_4_neighbour() -> anyhow::Result<()> {
        // A 2x2 instance in the middle of a 4x4 background.
        #[rustfmt::skip]
        let ids: [u16; 16] = [
            0, 0, 0, 0,
            0, 7, 7, 0,
            0, 7, 7, 0,
            0, 0, 0, 0,
        ];
        #[rustfmt::skip]
        let expected = [
            0., 1., 1., 0.,
            1., 1., 1., 1.,
            1., 1., 1., 1.,
            0., 1., 1., 0.,
        ];
        assert_eq!(instance_edges(&ids, 4, 4)?, expected);
        let input = generator_input(&[0u8; 16], &ids, 4, 4, 2, &Device::Cpu)?;
        assert_eq!(input.dims(), &[3, 4, 4]);
        Ok(())
    }

    #[test]
    fn rgb_round_trip() -> anyhow::Result<()> {
        let rgb: Vec<u8> = (0..2 * 3 * 3).map(|i| (i * 14) as u8).collect();
        let t = image_from_rgb8(&rgb, 2, 3, &Device::Cpu)?;
        assert_eq!(t.dims(), &[3, 2, 3]);
        assert_eq!(image_to_rgb8(&t)?, rgb);
        Ok(())
    }
}

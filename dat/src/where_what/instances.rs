//! Instance utilities: maps resampled to the layout resolution, real instances found, erased
//! and turned into training batches.

use std::collections::HashMap;

use candle_core::{Device, Tensor};

use super::{WhereWhatConfig, check_map_len};
use crate::encoding::generator_input;

/// Nearest-neighbour resampling (pixel centres) of a row-major map.
pub fn resample_nearest<T: Copy>(
    src: &[T],
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<T> {
    let mut out = Vec::with_capacity(out_h * out_w);
    for y in 0..out_h {
        let sy = ((y * 2 + 1) * height / (2 * out_h)).min(height - 1);
        for x in 0..out_w {
            let sx = ((x * 2 + 1) * width / (2 * out_w)).min(width - 1);
            out.push(src[sy * width + sx]);
        }
    }
    out
}

/// The Where/What input of a map: one-hot ⧺ instance edges at layout resolution,
/// (C + 1, lh, lw).
pub fn scene_tensor(
    cfg: &WhereWhatConfig,
    semantic: &[u8],
    instances: &[u32],
    height: usize,
    width: usize,
    device: &Device,
) -> crate::Result<Tensor> {
    check_map_len("semantic map", semantic.len(), height, width)?;
    check_map_len("instance map", instances.len(), height, width)?;
    let (lh, lw) = (cfg.layout_height, cfg.layout_width);
    let sem = resample_nearest(semantic, height, width, lh, lw);
    let inst = resample_nearest(instances, height, width, lh, lw);
    generator_input(&sem, &inst, lh, lw, cfg.num_classes, device)
}

/// A real instance of an insertable class, as the reconstruction path and the "real" side of
/// the discriminators see it.
#[derive(Debug, Clone)]
pub struct RealInstance {
    /// The map with this instance erased (see [`erase_instance`]), (C + 1, lh, lw).
    pub scene: Tensor,
    /// (s_x, s_y, t_x, t_y) of its bounding box.
    pub boxes: [f32; 4],
    /// Its shape on the box, m·m row-major in {0, 1}.
    pub mask: Vec<f32>,
    pub class_index: usize,
}

/// Pixel lists of the thing instances (ids ≥ 1000) of a map, by id.
fn instance_pixels(instances: &[u32]) -> Vec<(u32, Vec<usize>)> {
    let mut by_id: HashMap<u32, Vec<usize>> = HashMap::new();
    for (p, &id) in instances.iter().enumerate() {
        if id >= 1000 {
            by_id.entry(id).or_default().push(p);
        }
    }
    let mut v: Vec<_> = by_id.into_iter().collect();
    v.sort_by_key(|(id, _)| *id);
    v
}

/// Removes one instance from the maps: each of its pixels takes the labels of the nearest
/// pixel below it in its column that is not part of the instance (above it if none), as
/// the ground an object stands on continues under it.
pub fn erase_instance(semantic: &mut [u8], instances: &mut [u32], width: usize, id: u32) {
    let height = semantic.len() / width.max(1);
    for x in 0..width {
        for y in 0..height {
            let p = y * width + x;
            if instances[p] != id {
                continue;
            }
            let below = (y + 1..height)
                .map(|yy| yy * width + x)
                .find(|&q| instances[q] != id);
            let above = (0..y)
                .rev()
                .map(|yy| yy * width + x)
                .find(|&q| instances[q] != id);
            if let Some(q) = below.or(above) {
                semantic[p] = semantic[q];
                instances[p] = instances[q];
            } else {
                semantic[p] = crate::encoding::IGNORE;
                instances[p] = 0;
            }
        }
    }
}

/// Every instance of an insertable class in a map (with at least 4 pixels).
pub fn real_instances(
    cfg: &WhereWhatConfig,
    semantic: &[u8],
    instances: &[u32],
    height: usize,
    width: usize,
    device: &Device,
) -> crate::Result<Vec<RealInstance>> {
    check_map_len("semantic map", semantic.len(), height, width)?;
    check_map_len("instance map", instances.len(), height, width)?;
    let m = cfg.mask_size;
    let mut out = Vec::new();
    for (id, pixels) in instance_pixels(instances) {
        if pixels.len() < 4 {
            continue;
        }
        let mut counts = [0usize; 256];
        pixels
            .iter()
            .for_each(|&p| counts[semantic[p] as usize] += 1);
        let class = (0..256).max_by_key(|&c| counts[c]).unwrap_or(0) as u8;
        let Ok(class_index) = cfg.class_index(class) else {
            continue;
        };
        let (mut y0, mut y1, mut x0, mut x1) = (usize::MAX, 0, usize::MAX, 0);
        for &p in &pixels {
            let (y, x) = (p / width, p % width);
            (y0, y1, x0, x1) = (y0.min(y), y1.max(y), x0.min(x), x1.max(x));
        }
        let (bh, bw) = (y1 + 1 - y0, x1 + 1 - x0);
        let boxes = [
            bw as f32 / width as f32,
            bh as f32 / height as f32,
            (2 * x0 + bw) as f32 / width as f32 - 1.,
            (2 * y0 + bh) as f32 / height as f32 - 1.,
        ];
        let mut mask = vec![0f32; m * m];
        for i in 0..m {
            let y = y0 + ((2 * i + 1) * bh / (2 * m)).min(bh - 1);
            for j in 0..m {
                let x = x0 + ((2 * j + 1) * bw / (2 * m)).min(bw - 1);
                if instances[y * width + x] == id {
                    mask[i * m + j] = 1.;
                }
            }
        }
        let (mut sem, mut inst) = (semantic.to_vec(), instances.to_vec());
        erase_instance(&mut sem, &mut inst, width, id);
        let scene = scene_tensor(cfg, &sem, &inst, height, width, device)?;
        out.push(RealInstance {
            scene,
            boxes,
            mask,
            class_index,
        });
    }
    Ok(out)
}

/// Stacks real instances into the training loop's tensors [scene, boxes, masks, class].
pub fn instance_tensors(
    cfg: &WhereWhatConfig,
    items: &[RealInstance],
    device: &Device,
) -> crate::Result<Vec<Tensor>> {
    if items.is_empty() {
        return Err(crate::Error::Input(
            "no instances of an insertable class".into(),
        ));
    }
    let m = cfg.mask_size;
    let n = cfg.n_insert();
    let scenes = Tensor::stack(
        &items.iter().map(|i| i.scene.clone()).collect::<Vec<_>>(),
        0,
    )?;
    let boxes: Vec<f32> = items.iter().flat_map(|i| i.boxes).collect();
    let masks: Vec<f32> = items.iter().flat_map(|i| i.mask.iter().copied()).collect();
    let mut class = vec![0f32; items.len() * n];
    items
        .iter()
        .enumerate()
        .for_each(|(k, i)| class[k * n + i.class_index] = 1.);
    Ok(vec![
        scenes,
        Tensor::from_vec(boxes, (items.len(), 4), device)?,
        Tensor::from_vec(masks, (items.len(), 1, m, m), device)?,
        Tensor::from_vec(class, (items.len(), n), device)?,
    ])
}

//! Images for people: palette-coloured semantic maps, randomly coloured instance
//! maps and the preview grid of `parl-client sim preview`.

use image::{Rgb, RgbImage};

use crate::classes;
use crate::environments::Environment;
use crate::frames::{Frame, balanced_eval_set};
use crate::render::{InstanceMap, SemanticMap};

/// Semantic map in the Cityscapes palette.
pub fn semantic_to_rgb(map: &SemanticMap) -> RgbImage {
    RgbImage::from_fn(map.width(), map.height(), |x, y| {
        Rgb(classes::color(map.get_pixel(x, y).0[0]))
    })
}

/// Instance map with a pseudo-random colour per instance (black for stuff).
pub fn instance_to_rgb(map: &InstanceMap) -> RgbImage {
    RgbImage::from_fn(map.width(), map.height(), |x, y| {
        let id = map.get_pixel(x, y).0[0] as u32;
        if id == 0 {
            return Rgb([0, 0, 0]);
        }
        let mut h = id.wrapping_mul(0x9e37_79b9);
        h ^= h >> 15;
        h = h.wrapping_mul(0x85eb_ca6b);
        h ^= h >> 13;
        Rgb([
            64 + (h & 0xbf) as u8,
            64 + ((h >> 8) & 0xbf) as u8,
            64 + ((h >> 16) & 0xbf) as u8,
        ])
    })
}

/// One row `frame | semantic | instance` per (environment, task): one frame of
/// each task type for every environment (the third of six frames spread over its
/// scenario), separated by 2-pixel gaps.
pub fn preview_grid(envs: &[Environment], seed: u64, height: u32, width: u32) -> RgbImage {
    let frames: Vec<Frame> = envs
        .iter()
        .flat_map(|env| {
            balanced_eval_set(env, seed, 6, height, width)
                .into_iter()
                .skip(2)
                .step_by(6)
        })
        .collect();
    let gap = 2;
    let grid_w = 3 * width + 2 * gap;
    let grid_h = frames.len() as u32 * (height + gap);
    let mut grid = RgbImage::from_pixel(grid_w, grid_h.max(1), Rgb([255, 255, 255]));
    for (row, frame) in frames.iter().enumerate() {
        let y = row as u32 * (height + gap);
        let tiles = [
            frame.rgb.clone(),
            semantic_to_rgb(&frame.semantic),
            instance_to_rgb(&frame.instance),
        ];
        for (col, tile) in tiles.iter().enumerate() {
            image::imageops::replace(
                &mut grid,
                tile,
                (col as u32 * (width + gap)) as i64,
                y as i64,
            );
        }
    }
    grid
}

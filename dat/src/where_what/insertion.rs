//! Insertion: learned placement followed by the validity check of the module docs.

use std::collections::HashMap;

use candle_core::Tensor;
use rand::RngCore;

use super::instances::scene_tensor;
use super::{InsertClass, WhereWhat, check_map_len, gaussian};
use crate::spatial::place;

/// One inserted instance.
#[derive(Debug, Clone, PartialEq)]
pub struct InsertedInstance {
    pub id: u32,
    pub class: u8,
    pub pixels: usize,
    /// (s_x, s_y, t_x, t_y) the where-module chose.
    pub boxes: [f32; 4],
}

/// The maps after insertion.
#[derive(Debug, Clone)]
pub struct Insertion {
    pub semantic: Vec<u8>,
    pub instances: Vec<u32>,
    pub inserted: Vec<InsertedInstance>,
    /// Candidates the validity check rejected, by rule.
    pub rejected: Rejections,
}

/// Counts of rejected candidates per validity rule (see the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejections {
    pub empty: usize,
    pub outside_image: usize,
    pub overlap: usize,
    pub no_support: usize,
}

impl Rejections {
    pub fn total(&self) -> usize {
        self.empty + self.outside_image + self.overlap + self.no_support
    }

    fn count(&mut self, r: Rejection) {
        match r {
            Rejection::Empty => self.empty += 1,
            Rejection::OutsideImage => self.outside_image += 1,
            Rejection::Overlap => self.overlap += 1,
            Rejection::NoSupport => self.no_support += 1,
        }
    }
}

/// Why a candidate was rejected (validity rules 1–4 of the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rejection {
    Empty,
    OutsideImage,
    Overlap,
    NoSupport,
}

impl WhereWhat {
    /// Inserts up to `k` new instances of `class` into the maps, one at a time (each sees the
    /// ones before it); an instance for which no candidate passes the validity check is
    /// skipped.
    #[allow(clippy::too_many_arguments)]
    pub fn insert(
        &self,
        semantic: &[u8],
        instances: &[u32],
        height: usize,
        width: usize,
        class: u8,
        k: usize,
        rng: &mut dyn RngCore,
    ) -> crate::Result<Insertion> {
        check_map_len("semantic map", semantic.len(), height, width)?;
        check_map_len("instance map", instances.len(), height, width)?;
        let ci = self.cfg.class_index(class)?;
        let spec = &self.cfg.classes[ci];
        let device = self.where_gen.init_box.device().clone();
        let tries = self.cfg.max_tries.max(1);
        let n = self.cfg.n_insert();
        let mut one_hot = vec![0f32; tries * n];
        (0..tries).for_each(|t| one_hot[t * n + ci] = 1.);
        let class_t = Tensor::from_vec(one_hot, (tries, n), &device)?;
        let mut out = Insertion {
            semantic: semantic.to_vec(),
            instances: instances.to_vec(),
            inserted: Vec::new(),
            rejected: Rejections::default(),
        };
        for _ in 0..k {
            let scene = scene_tensor(
                &self.cfg,
                &out.semantic,
                &out.instances,
                height,
                width,
                &device,
            )?;
            let scene = scene
                .unsqueeze(0)?
                .broadcast_as((
                    tries,
                    self.cfg.scene_channels(),
                    self.cfg.layout_height,
                    self.cfg.layout_width,
                ))?
                .contiguous()?;
            let z_w = gaussian(rng, tries, self.cfg.z_dim, &device)?;
            let z_s = gaussian(rng, tries, self.cfg.z_dim, &device)?;
            let (boxes, masks) = self.propose(&scene, &class_t, &z_w, &z_s)?;
            let placed = place(&masks, &self.safe_boxes(&boxes)?, height, width)?;
            let placed = placed.reshape((tries, height * width))?.to_vec2::<f32>()?;
            let boxes = boxes.to_vec2::<f32>()?;
            let mut accepted = None;
            for t in 0..tries {
                let pixels: Vec<usize> = (0..height * width)
                    .filter(|&p| placed[t][p] > 0.5)
                    .collect();
                match self.validate(&out, &pixels, &boxes[t], spec, width) {
                    Ok(()) => {
                        accepted = Some((t, pixels));
                        break;
                    }
                    Err(r) => out.rejected.count(r),
                }
            }
            let Some((t, pixels)) = accepted else {
                continue;
            };
            let id = next_instance_id(&out.instances, spec.instance_class_id);
            for &p in &pixels {
                out.semantic[p] = class;
                out.instances[p] = id;
            }
            out.inserted.push(InsertedInstance {
                id,
                class,
                pixels: pixels.len(),
                boxes: [boxes[t][0], boxes[t][1], boxes[t][2], boxes[t][3]],
            });
        }
        Ok(out)
    }

    fn validate(
        &self,
        maps: &Insertion,
        pixels: &[usize],
        b: &[f32],
        spec: &InsertClass,
        width: usize,
    ) -> std::result::Result<(), Rejection> {
        if pixels.len() < 2 {
            return Err(Rejection::Empty);
        }
        let tol = 0.02;
        if b[0] <= 0. || b[1] <= 0. || b[2].abs() + b[0] > 1. + tol || b[3].abs() + b[1] > 1. + tol
        {
            return Err(Rejection::OutsideImage);
        }
        let occupied = |p: usize| {
            maps.instances[p] >= 1000 || self.cfg.occupied_classes.contains(&maps.semantic[p])
        };
        if pixels.iter().any(|&p| occupied(p)) {
            return Err(Rejection::Overlap);
        }
        if self.cfg.require_support {
            let mut bottom: HashMap<usize, usize> = HashMap::new();
            for &p in pixels {
                let e = bottom.entry(p % width).or_insert(p);
                *e = (*e).max(p);
            }
            let supported = bottom
                .values()
                .filter(|&&p| spec.support.contains(&maps.semantic[p]))
                .count();
            if (supported as f32) < self.cfg.support_fraction * bottom.len() as f32 {
                return Err(Rejection::NoSupport);
            }
        }
        Ok(())
    }
}

/// `class_id * 1000 + k` with k one past the largest k of that class already in the map.
pub(super) fn next_instance_id(instances: &[u32], class_id: u32) -> u32 {
    let base = class_id * 1000;
    let k = instances
        .iter()
        .filter(|&&id| id >= base && id < base + 1000)
        .map(|&id| id - base + 1)
        .max()
        .unwrap_or(0);
    base + k.min(999)
}

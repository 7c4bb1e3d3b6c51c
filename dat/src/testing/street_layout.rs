//! A synthetic street layout for exercising Where/What without a world: a road trapezoid with
//! sidewalks, buildings, terrain and sky, one or two cars on the road and a pedestrian beside
//! it. Unit tests and the plausibility example train and measure on it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Layout height, pixels.
pub const H: usize = 32;
/// Layout width, pixels.
pub const W: usize = 64;
/// Class ids used (PARL's class table: Cityscapes train ids).
pub const ROAD: u8 = 0;
pub const SIDEWALK: u8 = 1;
pub const CAR: u8 = 13;
pub const PERSON: u8 = 11;

/// The semantic and instance maps (row-major, `H`×`W`) of layout `seed`; instance ids are
/// `class * 1000 + k` for the cars and the pedestrian and the class id elsewhere.
pub fn synthetic_street_map(seed: u64) -> (Vec<u8>, Vec<u32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut sem = vec![10u8; H * W];
    let mut inst: Vec<u32> = vec![10; H * W];
    let cx = 32 + rng.random_range(-6i32..=6);
    let horizon = 12 + rng.random_range(0..3);
    for y in horizon..H {
        for x in 0..W {
            let c = if y < horizon + 4 {
                2
            } else {
                let half = 4. + (y - horizon - 4) as f32 * 1.6;
                let d = (x as f32 - cx as f32).abs();
                if d <= half {
                    ROAD
                } else if d <= half + 6. {
                    SIDEWALK
                } else {
                    9
                }
            };
            sem[y * W + x] = c;
            inst[y * W + x] = c as u32;
        }
    }
    let mut paint = |x0: i32, y0: usize, w: usize, h: usize, class: u8, id: u32| {
        for y in y0..(y0 + h).min(H) {
            for x in x0.max(0) as usize..((x0 + w as i32).max(0) as usize).min(W) {
                sem[y * W + x] = class;
                inst[y * W + x] = id;
            }
        }
    };
    for k in 0..rng.random_range(1..=2) {
        let (w, h) = (rng.random_range(6..10), rng.random_range(4..6));
        let bottom = 22 + 5 * k + rng.random_range(0..3);
        let x0 = cx + rng.random_range(-3i32..3) - w as i32 / 2;
        paint(x0, bottom - h, w, h, CAR, 13000 + k as u32);
    }
    let y = 24 + rng.random_range(0..6);
    let half = 4. + (y - horizon - 4) as f32 * 1.6;
    let side = if rng.random_bool(0.5) { -1. } else { 1. };
    let px = (cx as f32 + side * (half + 3.)) as i32;
    paint(px, y - 5, 2, 5, PERSON, 11000);
    (sem, inst)
}

//! Procedural shading: hashed value noise, colour arithmetic and fog.

use crate::environments::Rgb;

#[inline(always)]
pub(super) fn hash(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^ (h >> 15)
}

/// Uniform in [0, 1).
#[inline(always)]
pub(super) fn hash01(x: i32, y: i32, seed: u32) -> f32 {
    (hash(x, y, seed) >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Smooth 2-D value noise in [0, 1).
pub(super) fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (xi, yi) = (floor(x), floor(y));
    let (tx, ty) = (x - xi, y - yi);
    let (tx, ty) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (xi, yi) = (xi as i32, yi as i32);
    let a = hash01(xi, yi, seed);
    let b = hash01(xi + 1, yi, seed);
    let c = hash01(xi, yi + 1, seed);
    let d = hash01(xi + 1, yi + 1, seed);
    let top = a + (b - a) * tx;
    let bot = c + (d - c) * tx;
    top + (bot - top) * ty
}

/// Adds `weight · value_noise(x0 + u·dx, y)` to `out[u]`, hashing each lattice
/// cell once per row instead of once per pixel.
pub(super) fn add_value_noise_row(
    out: &mut [f32],
    x0: f32,
    dx: f32,
    y: f32,
    seed: u32,
    weight: f32,
) {
    let yf = floor(y);
    let ty = y - yf;
    let ty = ty * ty * (3.0 - 2.0 * ty);
    let yi = yf as i32;
    let mut cell = i32::MIN;
    let (mut top_l, mut top_r, mut bot_l, mut bot_r) = (0.0, 0.0, 0.0, 0.0);
    for (u, o) in out.iter_mut().enumerate() {
        let x = x0 + u as f32 * dx;
        let xf = floor(x);
        let xi = xf as i32;
        if xi != cell {
            cell = xi;
            top_l = hash01(xi, yi, seed);
            top_r = hash01(xi + 1, yi, seed);
            bot_l = hash01(xi, yi + 1, seed);
            bot_r = hash01(xi + 1, yi + 1, seed);
        }
        let tx = x - xf;
        let tx = tx * tx * (3.0 - 2.0 * tx);
        let top = top_l + (top_r - top_l) * tx;
        let bot = bot_l + (bot_r - bot_l) * tx;
        *o += weight * (top + (bot - top) * ty);
    }
}

#[inline(always)]
pub(super) fn mul(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}

#[inline(always)]
pub(super) fn tinted(c: Rgb, tint: Rgb) -> Rgb {
    [c[0] * tint[0], c[1] * tint[1], c[2] * tint[2]]
}

#[inline(always)]
pub(super) fn put(rgb: &mut [u8], i: usize, c: Rgb, fog: f32, fog_color: Rgb) {
    let g = 1.0 - fog;
    rgb[3 * i] = (c[0] * g + fog_color[0] * fog).clamp(0.0, 255.0) as u8;
    rgb[3 * i + 1] = (c[1] * g + fog_color[1] * fog).clamp(0.0, 255.0) as u8;
    rgb[3 * i + 2] = (c[2] * g + fog_color[2] * fog).clamp(0.0, 255.0) as u8;
}

/// `floor` without a libm call (baseline x86-64 has no SSE4.1 `roundss`);
/// exact for |x| < 2³¹, which covers every coordinate here.
#[inline(always)]
pub(super) fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x { t - 1.0 } else { t }
}

#[inline(always)]
pub(super) fn frac(x: f32) -> f32 {
    x - floor(x)
}

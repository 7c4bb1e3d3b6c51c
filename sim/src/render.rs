//! Ego-camera rendering: RGB frame, semantic map and instance map in one pass, so
//! the three agree pixel for pixel.
//!
//! A pinhole camera looks along the ego heading from [`Camera::height`] above a
//! flat ground. Each image row below the horizon sees the ground at one depth
//! `z = f·h / (v − v_h)`; per row we precompute where the road centre crosses
//! that depth, its relative heading and arc length, so that the road coordinate
//! of a pixel is linear in its column (`d = d0 + u·dd`) and the ground costs a
//! few flops per pixel. Buildings are vertical quads along the road, everything
//! else camera-facing billboards, all depth-tested against one z-buffer. The
//! renderer owns its scratch buffers: rendering allocates nothing per frame.

use image::{GrayImage, ImageBuffer, Luma, RgbImage};
use serde::{Deserialize, Serialize};

use crate::classes::{self, NUM_CLASSES};
use crate::environments::{Rgb, Style};
use crate::world::{EgoState, PropKind, VehicleKind, World};

/// Semantic map: one class id (see [`crate::classes`]) per pixel.
pub type SemanticMap = GrayImage;
/// Instance map: `class_id * 1000 + k` for thing pixels, 0 elsewhere.
pub type InstanceMap = ImageBuffer<Luma<u16>, Vec<u16>>;

/// Default frame height and width (design: "Data").
pub const DEFAULT_HEIGHT: u32 = 64;
pub const DEFAULT_WIDTH: u32 = 128;

/// The ego camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Height above the ground (m).
    pub height: f32,
    /// Horizontal field of view (rad).
    pub hfov: f32,
    /// Horizon row as a fraction of the image height (a slight downward pitch).
    pub horizon: f32,
    /// Camera position ahead of the ego reference point (m).
    pub forward_offset: f32,
    /// Objects beyond this depth (m) are not drawn.
    pub object_depth: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            height: 1.4,
            hfov: 90f32.to_radians(),
            horizon: 0.42,
            forward_offset: 1.5,
            object_depth: 120.0,
        }
    }
}

/// Output images of one frame (reusable across frames).
#[derive(Debug, Clone)]
pub struct FrameBuffers {
    pub rgb: RgbImage,
    pub semantic: SemanticMap,
    pub instance: InstanceMap,
}

impl FrameBuffers {
    pub fn new(height: u32, width: u32) -> Self {
        FrameBuffers {
            rgb: RgbImage::new(width, height),
            semantic: SemanticMap::new(width, height),
            instance: InstanceMap::new(width, height),
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct RowGeom {
    z: f32,
    /// Road lateral offset at column 0 and its change per column.
    d0: f32,
    dd: f32,
    /// Along-road arc length of the road centre at this depth, and tan of the
    /// relative heading (arc length of a pixel = s + d·tan φ).
    s: f32,
    tan_phi: f32,
    /// Right-offset (m) of column 0 and its change per column (for headlights).
    x0: f32,
    dx: f32,
    fog: f32,
}

#[derive(Debug, Clone, Copy)]
struct CentrePoint {
    fwd: f32,
    right: f32,
    phi: f32,
    s: f32,
}

#[derive(Debug, Clone, Copy)]
enum Shape {
    Vehicle(VehicleKind, Rgb),
    Person { shirt: Rgb, trousers: Rgb },
    Post(Rgb),
    Lamp,
    SignPlate(Rgb),
    LightBox(u8),
    Trunk(Rgb),
    Crown { conifer: bool },
}

#[derive(Debug, Clone, Copy)]
struct Billboard {
    z: f32,
    right: f32,
    width: f32,
    bottom: f32,
    top: f32,
    class: u8,
    shape: Shape,
    /// Hash seed of the object (texture variation).
    seed: u32,
}

/// A vehicle to draw: its back as a billboard (when in front of the camera) and
/// the side facing the camera as a quad along the road.
#[derive(Debug, Clone, Copy)]
struct VehicleDraw {
    /// Camera depth of the vehicle centre (draw order).
    z: f32,
    back: Option<Billboard>,
    /// Camera-space ground points of the side's back and front ends.
    side: Option<((f32, f32), (f32, f32))>,
    kind: VehicleKind,
    color: Rgb,
}

/// Renders frames of one resolution; holds scratch buffers.
#[derive(Debug)]
pub struct Renderer {
    width: usize,
    height: usize,
    camera: Camera,
    f: f32,
    cx: f32,
    vh: f32,
    zbuf: Vec<f32>,
    rows: Vec<RowGeom>,
    centre: Vec<CentrePoint>,
    skyline: Vec<f32>,
    cloud: Vec<f32>,
    billboards: Vec<Billboard>,
    vehicles: Vec<VehicleDraw>,
    next_k: [u16; NUM_CLASSES],
}

/// Camera pose in world coordinates.
#[derive(Debug, Clone, Copy)]
struct Pose {
    x: f32,
    y: f32,
    cos: f32,
    sin: f32,
    yaw: f32,
}

impl Pose {
    #[inline]
    fn to_cam_point(self, (x, y): (f32, f32)) -> (f32, f32) {
        self.to_cam(x, y)
    }

    /// (forward, right) of a world point.
    #[inline]
    fn to_cam(self, x: f32, y: f32) -> (f32, f32) {
        let (dx, dy) = (x - self.x, y - self.y);
        (dx * self.cos + dy * self.sin, dx * self.sin - dy * self.cos)
    }
}

#[inline(always)]
fn hash(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^ (h >> 15)
}

/// Uniform in [0, 1).
#[inline(always)]
fn hash01(x: i32, y: i32, seed: u32) -> f32 {
    (hash(x, y, seed) >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Smooth 2-D value noise in [0, 1).
fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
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
fn add_value_noise_row(out: &mut [f32], x0: f32, dx: f32, y: f32, seed: u32, weight: f32) {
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
fn mul(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}

#[inline(always)]
fn tinted(c: Rgb, tint: Rgb) -> Rgb {
    [c[0] * tint[0], c[1] * tint[1], c[2] * tint[2]]
}

#[inline(always)]
fn put(rgb: &mut [u8], i: usize, c: Rgb, fog: f32, fog_color: Rgb) {
    let g = 1.0 - fog;
    rgb[3 * i] = (c[0] * g + fog_color[0] * fog).clamp(0.0, 255.0) as u8;
    rgb[3 * i + 1] = (c[1] * g + fog_color[1] * fog).clamp(0.0, 255.0) as u8;
    rgb[3 * i + 2] = (c[2] * g + fog_color[2] * fog).clamp(0.0, 255.0) as u8;
}

/// `floor` without a libm call (baseline x86-64 has no SSE4.1 `roundss`);
/// exact for |x| < 2³¹, which covers every coordinate here.
#[inline(always)]
fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x { t - 1.0 } else { t }
}

#[inline(always)]
fn frac(x: f32) -> f32 {
    x - floor(x)
}

/// Colours of one frame after lighting.
#[derive(Debug, Clone, Copy)]
struct Lit {
    asphalt: Rgb,
    marking: Rgb,
    sidewalk: Rgb,
    curb: Rgb,
    terrain: Rgb,
    shoulder: Rgb,
}

impl Renderer {
    pub fn new(height: u32, width: u32) -> Self {
        Self::with_camera(height, width, Camera::default())
    }

    pub fn with_camera(height: u32, width: u32, camera: Camera) -> Self {
        let (h, w) = (height as usize, width as usize);
        let f = 0.5 * width as f32 / (0.5 * camera.hfov).tan();
        Renderer {
            width: w,
            height: h,
            camera,
            f,
            cx: 0.5 * width as f32,
            vh: camera.horizon * height as f32,
            zbuf: vec![f32::INFINITY; w * h],
            rows: vec![RowGeom::default(); h],
            centre: Vec::with_capacity(160),
            skyline: vec![0.0; w],
            cloud: vec![0.0; w],
            billboards: Vec::with_capacity(256),
            vehicles: Vec::with_capacity(32),
            next_k: [0; NUM_CLASSES],
        }
    }

    pub fn height(&self) -> u32 {
        self.height as u32
    }

    pub fn width(&self) -> u32 {
        self.width as u32
    }

    /// Renders the ego's view into `out` (reallocated if its size differs from
    /// the renderer's).
    /// `noise_seed` varies the sensor noise and rain between frames.
    pub fn render(
        &mut self,
        world: &World,
        ego: &EgoState,
        noise_seed: u64,
        out: &mut FrameBuffers,
    ) {
        let size_ok = |w: u32, h: u32| w as usize == self.width && h as usize == self.height;
        if !(size_ok(out.rgb.width(), out.rgb.height())
            && size_ok(out.semantic.width(), out.semantic.height())
            && size_ok(out.instance.width(), out.instance.height()))
        {
            *out = FrameBuffers::new(self.height as u32, self.width as u32);
        }
        let style = &world.environment.style;
        let road = &world.road;
        let centre = road.pose_at(ego.s);
        let (ex, ey) = road.point(ego.s, ego.d);
        let yaw = centre.heading + ego.heading_error;
        let off = self.camera.forward_offset;
        let pose = Pose {
            x: ex + off * yaw.cos(),
            y: ey + off * yaw.sin(),
            cos: yaw.cos(),
            sin: yaw.sin(),
            yaw,
        };
        self.zbuf.fill(f32::INFINITY);
        self.next_k = [0; NUM_CLASSES];
        self.row_geometry(world, &pose, ego.s + off);
        let seed = (noise_seed as u32) ^ ((noise_seed >> 32) as u32).wrapping_mul(0x9e37_79b9);
        self.sky(style, &pose, out);
        self.ground(world, out);
        self.buildings(world, ego, &pose, out);
        self.collect_vehicles(world, ego, &pose);
        self.draw_vehicles(style, out);
        self.collect_billboards(world, ego, &pose);
        self.draw_billboards(style, out);
        self.sensor_noise(style, seed, out);
    }

    fn row_geometry(&mut self, world: &World, pose: &Pose, camera_s: f32) {
        let road = &world.road;
        let style = &world.environment.style;
        self.centre.clear();
        for k in 0..150 {
            let s = camera_s - 3.0 + 1.5 * k as f32;
            let p = road.pose_at(s);
            let (fwd, right) = pose.to_cam(p.x, p.y);
            let phi = wrap_angle(p.heading - pose.yaw);
            if let Some(last) = self.centre.last()
                && (fwd <= last.fwd || phi.abs() > 1.1)
            {
                break;
            }
            self.centre.push(CentrePoint { fwd, right, phi, s });
        }
        let (f, h, vh) = (self.f, self.camera.height, self.vh);
        let mut k = 0;
        for v in (0..self.height).rev() {
            let dv = v as f32 + 0.5 - vh;
            if dv <= 0.0 {
                self.rows[v].z = f32::INFINITY;
                continue;
            }
            let z = f * h / dv;
            let n = self.centre.len();
            while k + 2 < n && self.centre[k + 1].fwd < z {
                k += 1;
            }
            let (a, b) = (self.centre[k], self.centre[(k + 1).min(n - 1)]);
            let (right, phi, s) = if n >= 2 && z <= b.fwd {
                let t = ((z - a.fwd) / (b.fwd - a.fwd)).clamp(0.0, 1.0);
                (
                    a.right + (b.right - a.right) * t,
                    a.phi + (b.phi - a.phi) * t,
                    a.s + (b.s - a.s) * t,
                )
            } else {
                let last = self.centre[n - 1];
                let dz = z - last.fwd;
                (
                    last.right - dz * last.phi.tan(),
                    last.phi,
                    last.s + dz / last.phi.cos(),
                )
            };
            let cos_phi = phi.cos();
            let x0 = (0.5 - self.cx) * z / f;
            let dx = z / f;
            self.rows[v] = RowGeom {
                z,
                d0: -(x0 - right) * cos_phi,
                dd: -dx * cos_phi,
                s,
                tan_phi: phi.tan(),
                x0,
                dx,
                fog: 1.0 - (-z / style.fog_distance).exp(),
            };
        }
    }

    fn sky(&mut self, style: &Style, pose: &Pose, out: &mut FrameBuffers) {
        let (w, vh, f) = (self.width, self.vh, self.f);
        let band = 0.09 * self.height as f32;
        for u in 0..w {
            let az = ((u as f32 + 0.5 - self.cx) / f).atan() - pose.yaw;
            self.skyline[u] = if style.skyline_buildings {
                let cell = (az * 14.0).floor() as i32;
                band * (0.25 + 0.75 * hash01(cell, 7, 11))
            } else {
                let x = az * 30.0;
                band * (0.35 + 0.45 * value_noise(x, 0.0, 5) + 0.2 * hash01(x.floor() as i32, 3, 2))
            };
        }
        let sky_rows = (vh.ceil() as usize).min(self.height);
        let skyline_class = if style.skyline_buildings {
            classes::BUILDING
        } else {
            classes::VEGETATION
        };
        let skyline_color = style.skyline;
        let rgb: &mut [u8] = &mut out.rgb;
        let sem: &mut [u8] = &mut out.semantic;
        let ins: &mut [u16] = &mut out.instance;
        for v in 0..sky_rows {
            let above = vh - (v as f32 + 0.5);
            let t = (above / vh).clamp(0.0, 1.0).powf(0.7);
            let base = [
                style.sky_horizon[0] + (style.sky_zenith[0] - style.sky_horizon[0]) * t,
                style.sky_horizon[1] + (style.sky_zenith[1] - style.sky_horizon[1]) * t,
                style.sky_horizon[2] + (style.sky_zenith[2] - style.sky_horizon[2]) * t,
            ];
            let cy = v as f32 / (0.12 * self.height as f32);
            if style.clouds > 0.0 {
                let (x0, dx) = (-pose.yaw * 0.35 * 7.0, 7.0 / w as f32);
                self.cloud.fill(0.0);
                add_value_noise_row(&mut self.cloud, x0, dx, cy, 17, 0.7);
                add_value_noise_row(&mut self.cloud, 2.3 * x0, 2.3 * dx, 2.3 * cy, 23, 0.3);
            }
            for u in 0..w {
                let i = v * w + u;
                ins[i] = 0;
                if above < self.skyline[u] {
                    sem[i] = skyline_class;
                    put(rgb, i, skyline_color, 0.35, style.fog);
                    continue;
                }
                sem[i] = classes::SKY;
                let mut c = base;
                if style.clouds > 0.0 {
                    let amount = ((self.cloud[u] - (1.0 - style.clouds)) * 3.0).clamp(0.0, 1.0);
                    c = [
                        c[0] + (style.cloud_color[0] - c[0]) * amount,
                        c[1] + (style.cloud_color[1] - c[1]) * amount,
                        c[2] + (style.cloud_color[2] - c[2]) * amount,
                    ];
                }
                put(rgb, i, c, 0.0, style.fog);
            }
        }
    }

    fn ground(&mut self, world: &World, out: &mut FrameBuffers) {
        let style = &world.environment.style;
        let tint = mul(style.tint, style.ambient);
        let lit = Lit {
            asphalt: tinted(style.asphalt, tint),
            marking: tinted(style.marking, tint),
            sidewalk: tinted(style.sidewalk, tint),
            curb: tinted(style.curb, tint),
            terrain: tinted(style.terrain, tint),
            shoulder: tinted(mul(style.terrain, 1.15), tint),
        };
        let lane = world.road.lane_width;
        let sw = world.road.sidewalk_width;
        let shoulder = if sw > 0.0 { sw } else { 1.0 };
        let w = self.width;
        let first = (self.vh.ceil() as usize).min(self.height);
        let rgb: &mut [u8] = &mut out.rgb;
        let sem: &mut [u8] = &mut out.semantic;
        let ins: &mut [u16] = &mut out.instance;
        for v in first..self.height {
            let r = self.rows[v];
            if !r.z.is_finite() {
                continue;
            }
            let mark_half = (0.075f32).max(0.35 * r.dd.abs());
            let tex_fade = (1.0 - r.z / 60.0).max(0.0);
            // Grain about one pixel wide (at least 8 cm): fine texture, no blocks.
            let grain_scale = 1.0 / r.dd.abs().max(0.08);
            let headlight = if style.headlights {
                1.6 * (-r.z / 16.0).exp()
            } else {
                0.0
            };
            let beam = 1.0 / (1.2 + 0.22 * r.z);
            let (mut d, mut x) = (r.d0, r.x0);
            for u in 0..w {
                let i = v * w + u;
                let ad = d.abs();
                let s = r.s + d * r.tan_phi;
                let (class, base, tex_amp) = if ad < lane {
                    let centre_dash = ad < mark_half && frac(s / 9.0) < 0.45;
                    let edge_line = (ad - (lane - 0.25)).abs() < mark_half;
                    if centre_dash || edge_line {
                        (classes::LANE_MARKING, lit.marking, 0.05)
                    } else {
                        (classes::ROAD, lit.asphalt, style.asphalt_texture)
                    }
                } else if ad < lane + shoulder {
                    if sw > 0.0 {
                        let off = ad - lane;
                        if off < 0.25 {
                            (classes::SIDEWALK, lit.curb, 0.05)
                        } else if frac(s / 1.6) < 0.07 || frac(off / 1.6) < 0.07 {
                            (classes::SIDEWALK, mul(lit.sidewalk, 0.8), 0.05)
                        } else {
                            (classes::SIDEWALK, lit.sidewalk, 0.08)
                        }
                    } else {
                        (classes::TERRAIN, lit.shoulder, style.terrain_texture)
                    }
                } else {
                    (classes::TERRAIN, lit.terrain, style.terrain_texture)
                };
                let grain = hash01((s * grain_scale) as i32, (d * grain_scale) as i32, 99) - 0.5;
                let mut k = 1.0 + 2.0 * tex_amp * tex_fade * grain;
                if style.headlights {
                    let q = x * beam;
                    k *= 1.0 + headlight / (1.0 + q * q * q * q) / style.ambient.max(0.1);
                }
                sem[i] = class;
                ins[i] = 0;
                put(rgb, i, mul(base, k), r.fog, style.fog);
                d += r.dd;
                x += r.dx;
            }
        }
    }

    fn light_at(&self, style: &Style, z: f32, right: f32) -> f32 {
        let mut k = 1.0;
        if style.headlights {
            let q = right / (1.2 + 0.22 * z);
            k += 1.6 * (-z / 16.0).exp() / (1.0 + q * q * q * q) / style.ambient.max(0.1);
        }
        k
    }

    fn buildings(&mut self, world: &World, ego: &EgoState, pose: &Pose, out: &mut FrameBuffers) {
        let style = &world.environment.style;
        let tint = mul(style.tint, style.ambient);
        let lo = world.buildings.partition_point(|b| b.s1 < ego.s - 30.0);
        for b in &world.buildings[lo..] {
            if b.s0 > ego.s + self.camera.object_depth {
                break;
            }
            let facade = tinted(b.color, tint);
            let side = b.d.signum();
            let p0 = pose.to_cam_point(world.road.point(b.s0, b.d));
            let p1 = pose.to_cam_point(world.road.point(b.s1, b.d));
            self.quad(
                p0,
                p1,
                (0.0, b.s1 - b.s0),
                b.height,
                style,
                out,
                |t, y, light| {
                    Some((
                        classes::BUILDING,
                        0,
                        building_pixel(b, facade, t, y, light, style),
                    ))
                },
            );
            if b.s0 > ego.s {
                let p2 = pose.to_cam_point(world.road.point(b.s0, b.d + side * b.depth));
                let end = mul(facade, 0.7);
                self.quad(
                    p2,
                    p0,
                    (0.0, b.depth),
                    b.height,
                    style,
                    out,
                    |t, y, light| {
                        Some((
                            classes::BUILDING,
                            0,
                            building_pixel(b, end, t, y, light, style),
                        ))
                    },
                );
            }
        }
    }

    /// Draws a vertical quad standing on the ground between camera-space points
    /// `a` and `b` (forward, right), `height` metres tall, depth-tested. `pixel`
    /// gets the along-quad coordinate `t` (interpolated perspective-correctly
    /// over `t_range`), the height above ground `y` and the light level, and
    /// returns class, instance and lit colour, or `None` where transparent.
    /// Returns whether any pixel was drawn.
    #[allow(clippy::too_many_arguments)]
    fn quad(
        &mut self,
        a: (f32, f32),
        b: (f32, f32),
        t_range: (f32, f32),
        height: f32,
        style: &Style,
        out: &mut FrameBuffers,
        mut pixel: impl FnMut(f32, f32, f32) -> Option<(u8, u16, Rgb)>,
    ) -> bool {
        const NEAR: f32 = 0.3;
        let ((mut za, mut xa), (mut zb, mut xb)) = (a, b);
        let (mut ta, mut tb) = t_range;
        if za < NEAR && zb < NEAR {
            return false;
        }
        if za < NEAR || zb < NEAR {
            let t = (NEAR - za) / (zb - za);
            let (zc, xc, tc) = (NEAR, xa + (xb - xa) * t, ta + (tb - ta) * t);
            if za < NEAR {
                (za, xa, ta) = (zc, xc, tc);
            } else {
                (zb, xb, tb) = (zc, xc, tc);
            }
        }
        let ua = self.cx + self.f * xa / za;
        let ub = self.cx + self.f * xb / zb;
        let (ua, ub, za, zb, ta, tb) = if ua <= ub {
            (ua, ub, za, zb, ta, tb)
        } else {
            (ub, ua, zb, za, tb, ta)
        };
        let u_start = (ua - 0.5).ceil().max(0.0) as usize;
        let u_end = ((ub - 0.5).ceil().max(0.0) as usize).min(self.width);
        if u_start >= u_end || ub - ua < 1e-4 {
            return false;
        }
        let (f, h, vh, w) = (self.f, self.camera.height, self.vh, self.width);
        let (iza, izb) = (1.0 / za, 1.0 / zb);
        let rgb: &mut [u8] = &mut out.rgb;
        let sem: &mut [u8] = &mut out.semantic;
        let ins: &mut [u16] = &mut out.instance;
        let mut drawn = false;
        for u in u_start..u_end {
            let alpha = ((u as f32 + 0.5 - ua) / (ub - ua)).clamp(0.0, 1.0);
            let iz = iza + (izb - iza) * alpha;
            let z = 1.0 / iz;
            let t = (ta * iza + (tb * izb - ta * iza) * alpha) * z;
            let v_top = vh + f * (h - height) / z;
            let v_bot = vh + f * h / z;
            let v0 = (v_top - 0.5).ceil().max(0.0) as usize;
            let v1 = ((v_bot - 0.5).ceil().max(0.0) as usize).min(self.height);
            let fog = 1.0 - (-z / style.fog_distance).exp();
            let light = self.light_at(style, z, (u as f32 + 0.5 - self.cx) * z / f);
            for v in v0..v1 {
                let i = v * w + u;
                if self.zbuf[i] <= z {
                    continue;
                }
                let y = h - (v as f32 + 0.5 - vh) * z / f;
                let Some((class, instance, c)) = pixel(t, y, light) else {
                    continue;
                };
                self.zbuf[i] = z;
                sem[i] = class;
                ins[i] = instance;
                put(rgb, i, c, fog, style.fog);
                drawn = true;
            }
        }
        drawn
    }

    fn collect_billboards(&mut self, world: &World, ego: &EgoState, pose: &Pose) {
        self.billboards.clear();
        let style = &world.environment.style;
        let depth = self.camera.object_depth;
        let push = |me: &mut Self,
                    s: f32,
                    d: f32,
                    width: f32,
                    bottom: f32,
                    top: f32,
                    class: u8,
                    shape: Shape,
                    seed: u32| {
            let (x, y) = world.road.point(s, d);
            let (z, right) = pose.to_cam(x, y);
            if z < 0.8 || z > depth {
                return;
            }
            let half = 0.5 * me.f * width / z;
            let u = me.cx + me.f * right / z;
            if u + half < 0.0 || u - half > me.width as f32 {
                return;
            }
            me.billboards.push(Billboard {
                z,
                right,
                width,
                bottom,
                top,
                class,
                shape,
                seed,
            });
        };
        let lo = world.props.partition_point(|p| p.s < ego.s - 5.0);
        for (idx, p) in world.props[lo..].iter().enumerate() {
            if p.s > ego.s + depth {
                break;
            }
            let seed = (lo + idx) as u32;
            match p.kind {
                PropKind::Tree { height, crown } => {
                    push(
                        self,
                        p.s,
                        p.d,
                        0.35,
                        0.0,
                        0.5 * height,
                        classes::VEGETATION,
                        Shape::Trunk(style.trunk),
                        seed,
                    );
                    let bottom = if style.conifers {
                        0.15 * height
                    } else {
                        0.35 * height
                    };
                    let width = if style.conifers {
                        1.4 * crown
                    } else {
                        2.0 * crown
                    };
                    push(
                        self,
                        p.s - 0.01,
                        p.d,
                        width,
                        bottom,
                        height,
                        classes::VEGETATION,
                        Shape::Crown {
                            conifer: style.conifers,
                        },
                        seed,
                    );
                }
                PropKind::Pedestrian {
                    height,
                    shirt,
                    trousers,
                } => {
                    push(
                        self,
                        p.s,
                        p.d,
                        0.55,
                        0.0,
                        height,
                        classes::PERSON,
                        Shape::Person { shirt, trousers },
                        seed,
                    );
                }
                PropKind::StreetLight { height } => {
                    push(
                        self,
                        p.s,
                        p.d,
                        0.18,
                        0.0,
                        height,
                        classes::POLE,
                        Shape::Post(style.pole),
                        seed,
                    );
                    push(
                        self,
                        p.s - 0.01,
                        p.d,
                        0.9,
                        height - 0.25,
                        height,
                        classes::POLE,
                        Shape::Lamp,
                        seed,
                    );
                }
                PropKind::Sign => {
                    push(
                        self,
                        p.s,
                        p.d,
                        0.09,
                        0.0,
                        2.2,
                        classes::POLE,
                        Shape::Post(style.pole),
                        seed,
                    );
                    push(
                        self,
                        p.s - 0.01,
                        p.d,
                        0.75,
                        2.1,
                        2.85,
                        classes::TRAFFIC_SIGN,
                        Shape::SignPlate(style.sign),
                        seed,
                    );
                }
                PropKind::TrafficLight => {
                    push(
                        self,
                        p.s,
                        p.d,
                        0.14,
                        0.0,
                        3.2,
                        classes::POLE,
                        Shape::Post(style.pole),
                        seed,
                    );
                    push(
                        self,
                        p.s - 0.01,
                        p.d,
                        0.4,
                        3.0,
                        4.0,
                        classes::TRAFFIC_LIGHT,
                        Shape::LightBox((seed % 3) as u8),
                        seed,
                    );
                }
            }
        }
        self.billboards.sort_by(|a, b| b.z.total_cmp(&a.z));
    }

    fn collect_vehicles(&mut self, world: &World, ego: &EgoState, pose: &Pose) {
        self.vehicles.clear();
        let depth = self.camera.object_depth;
        let obstacles = world.obstacles.iter().map(|o| {
            let (s, d) = world.obstacle_position(o);
            (o, s, d)
        });
        let companions = world.companions.iter().map(|c| {
            let (s, d) = world.companion_position(c, ego.s);
            (c, s, d)
        });
        for (idx, (v, s, d)) in obstacles.chain(companions).enumerate() {
            if s < ego.s - 15.0 || s > ego.s + depth {
                continue;
            }
            let (length, width, height) = v.kind.size();
            let (back_s, front_s) = (s - 0.5 * length, s + 0.5 * length);
            let (bz, bright) = pose.to_cam_point(world.road.point(back_s, d));
            let (fz, _) = pose.to_cam_point(world.road.point(front_s, d));
            if fz < 0.3 {
                continue;
            }
            let back = (bz >= 0.8).then_some(Billboard {
                z: bz,
                right: bright,
                width,
                bottom: 0.0,
                top: height,
                class: v.kind.class(),
                shape: Shape::Vehicle(v.kind, v.color),
                seed: idx as u32,
            });
            // The camera sees the side it is on, once it is beside the body.
            let offset = ego.d - d;
            let side = (offset.abs() > 0.5 * width).then(|| {
                let sd = d + 0.5 * width * offset.signum();
                (
                    pose.to_cam_point(world.road.point(back_s, sd)),
                    pose.to_cam_point(world.road.point(front_s, sd)),
                )
            });
            let (cz, _) = pose.to_cam_point(world.road.point(s, d));
            self.vehicles.push(VehicleDraw {
                z: cz,
                back,
                side,
                kind: v.kind,
                color: v.color,
            });
        }
        self.vehicles.sort_by(|a, b| b.z.total_cmp(&a.z));
    }

    fn draw_vehicles(&mut self, style: &Style, out: &mut FrameBuffers) {
        let tint = mul(style.tint, style.ambient);
        let vehicles = std::mem::take(&mut self.vehicles);
        for v in &vehicles {
            let class = v.kind.class();
            let instance = classes::instance_id(class, self.next_k[class as usize].min(999));
            let mut drawn = false;
            if let Some((a, b)) = v.side {
                let (length, _, height) = v.kind.size();
                drawn |= self.quad(a, b, (0.0, 1.0), height, style, out, |t, y, light| {
                    vehicle_side_pixel(v.kind, v.color, t, 1.0 - y / height, length, height)
                        .map(|c| (class, instance, mul(tinted(c, tint), light)))
                });
            }
            if let Some(bb) = &v.back {
                drawn |= self.draw_billboard(bb, instance, style, out);
            }
            if drawn {
                self.next_k[class as usize] += 1;
            }
        }
        self.vehicles = vehicles;
    }

    fn draw_billboards(&mut self, style: &Style, out: &mut FrameBuffers) {
        let billboards = std::mem::take(&mut self.billboards);
        for bb in &billboards {
            let thing = classes::is_thing(bb.class);
            let instance = if thing {
                classes::instance_id(bb.class, self.next_k[bb.class as usize].min(999))
            } else {
                0
            };
            if self.draw_billboard(bb, instance, style, out) && thing {
                self.next_k[bb.class as usize] += 1;
            }
        }
        self.billboards = billboards;
    }

    /// Draws one camera-facing billboard; thing pixels get `instance`.
    /// Returns whether any pixel was drawn.
    fn draw_billboard(
        &mut self,
        bb: &Billboard,
        instance: u16,
        style: &Style,
        out: &mut FrameBuffers,
    ) -> bool {
        let (f, h, vh, w) = (self.f, self.camera.height, self.vh, self.width);
        let tint = mul(style.tint, style.ambient);
        let z = bb.z;
        let u_mid = self.cx + f * bb.right / z;
        let half = 0.5 * f * bb.width / z;
        let (ul, ur) = (u_mid - half, u_mid + half);
        let v_top = vh + f * (h - bb.top) / z;
        let v_bot = vh + f * (h - bb.bottom) / z;
        let u0 = (ul - 0.5).ceil().max(0.0) as usize;
        let u1 = ((ur - 0.5).ceil().max(0.0) as usize).min(w);
        let v0 = (v_top - 0.5).ceil().max(0.0) as usize;
        let v1 = ((v_bot - 0.5).ceil().max(0.0) as usize).min(self.height);
        if u0 >= u1 || v0 >= v1 {
            return false;
        }
        let mut drawn = false;
        let fog = 1.0 - (-z / style.fog_distance).exp();
        let light = self.light_at(style, z, bb.right);
        let (inv_w, inv_h) = (1.0 / (ur - ul), 1.0 / (v_bot - v_top));
        let rgb: &mut [u8] = &mut out.rgb;
        let sem: &mut [u8] = &mut out.semantic;
        let ins: &mut [u16] = &mut out.instance;
        for v in v0..v1 {
            let b = (v as f32 + 0.5 - v_top) * inv_h;
            for u in u0..u1 {
                let i = v * w + u;
                if self.zbuf[i] <= z {
                    continue;
                }
                let a = (u as f32 + 0.5 - ul) * inv_w;
                let Some((class, color, emissive)) =
                    shape_pixel(bb, a, b, style, (u as i32, v as i32))
                else {
                    continue;
                };
                let c = if emissive {
                    color
                } else {
                    mul(tinted(color, tint), light)
                };
                self.zbuf[i] = z;
                sem[i] = class;
                ins[i] = if classes::is_thing(class) {
                    instance
                } else {
                    0
                };
                put(rgb, i, c, fog, style.fog);
                drawn = true;
            }
        }
        drawn
    }

    fn sensor_noise(&self, style: &Style, seed: u32, out: &mut FrameBuffers) {
        if style.noise <= 0.0 && style.rain <= 0.0 {
            return;
        }
        let w = self.width;
        let streak = (self.height / 16).max(2) as i32;
        let amplitude = (2.0 * style.noise).round() as i32;
        let rain = (style.rain * 0.06 * 16_777_216.0) as u32;
        let offset = seed as i32 & 63;
        let rgb: &mut [u8] = &mut out.rgb;
        for (v, row) in rgb.chunks_exact_mut(3 * w).enumerate() {
            let band = (v as i32 + offset) / streak;
            for (u, px) in row.chunks_exact_mut(3).enumerate() {
                let n = hash(u as i32, v as i32, seed);
                // Uniform in [-amplitude/2, amplitude/2].
                let mut delta = (((n >> 8) & 0xff) as i32 * amplitude) / 255 - amplitude / 2;
                if rain > 0 && (hash(u as i32, band, seed ^ 0x55) >> 8) < rain {
                    delta += 45;
                }
                for c in px {
                    *c = (*c as i32 + delta).clamp(0, 255) as u8;
                }
            }
        }
    }
}

/// Lit colour of a façade point `t` metres along, `y` metres up.
fn building_pixel(
    b: &crate::world::Building,
    color: Rgb,
    t: f32,
    y: f32,
    light: f32,
    style: &Style,
) -> Rgb {
    let in_column = (0.25..0.72).contains(&frac(t / b.window_pitch));
    let window = in_column && (0.35..0.8).contains(&frac(y / 3.2)) && y > 1.2 && y < b.height - 0.8;
    if !window {
        return mul(color, light);
    }
    let win_x = floor(t / b.window_pitch) as i32;
    if style.lit_windows && hash01(win_x, (y / 3.2) as i32, b.s0.to_bits()) < 0.45 {
        style.window
    } else {
        mul(
            tinted(style.window, style.tint),
            style.ambient.max(0.3) * light * 0.6,
        )
    }
}

/// Colour of a vehicle's side at `a` (0 back → 1 front) and `b` (0 top → 1
/// bottom), `None` above the body where the cabin is narrower.
fn vehicle_side_pixel(
    kind: VehicleKind,
    body: Rgb,
    a: f32,
    b: f32,
    length: f32,
    height: f32,
) -> Option<Rgb> {
    let glass = [35.0, 45.0, 60.0];
    let tyre = [20.0, 20.0, 22.0];
    let wheel = |centre: f32| {
        let r = 0.36;
        let (dx, dy) = ((a - centre) * length, (1.0 - b) * height - r);
        dx * dx + dy * dy < r * r
    };
    match kind {
        VehicleKind::Car => {
            if wheel(0.18) || wheel(0.8) {
                return Some(tyre);
            }
            if b < 0.42 {
                let (t0, t1) = (
                    0.12 + 0.15 * (1.0 - b / 0.42),
                    0.78 - 0.2 * (1.0 - b / 0.42),
                );
                if a < t0 || a > t1 {
                    return None;
                }
                let window = b > 0.08 && a > t0 + 0.04 && a < t1 - 0.04 && (a - 0.47).abs() > 0.025;
                Some(if window { glass } else { mul(body, 0.8) })
            } else if b > 0.9 {
                Some(mul(body, 0.3))
            } else if (a - 0.5).abs() < 0.006 {
                Some(mul(body, 0.6))
            } else {
                Some(mul(body, 0.92 - 0.25 * (b - 0.42)))
            }
        }
        VehicleKind::Truck => {
            if wheel(0.12) || wheel(0.25) || wheel(0.88) {
                return Some(tyre);
            }
            if a > 0.78 {
                if b < 0.3 {
                    return None;
                }
                let window = (0.36..0.55).contains(&b) && a > 0.82;
                Some(if window { glass } else { body })
            } else if b < 0.75 && a < 0.76 {
                Some(mul([205.0, 205.0, 200.0], 0.9 - 0.1 * b))
            } else if b > 0.88 || a >= 0.76 {
                Some(mul(body, 0.3))
            } else {
                Some(mul(body, 0.7))
            }
        }
        VehicleKind::Bus => {
            if wheel(0.15) || wheel(0.82) {
                return Some(tyre);
            }
            let window = (0.12..0.45).contains(&b) && frac(a * 7.0) > 0.08;
            Some(if window {
                glass
            } else if b > 0.9 {
                mul(body, 0.3)
            } else {
                body
            })
        }
    }
}

fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a < -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

/// Colour and class of one pixel of a billboard at normalised coordinates
/// (`a` left→right, `b` top→bottom), `None` where the shape is transparent.
fn shape_pixel(
    bb: &Billboard,
    a: f32,
    b: f32,
    style: &Style,
    px: (i32, i32),
) -> Option<(u8, Rgb, bool)> {
    let class = bb.class;
    match bb.shape {
        Shape::Vehicle(kind, body) => {
            vehicle_pixel(kind, body, a, b, style).map(|(c, e)| (class, c, e))
        }
        Shape::Person { shirt, trousers } => {
            let skin = [205.0, 160.0, 130.0];
            if b < 0.14 {
                (0.3..0.7).contains(&a).then_some((class, skin, false))
            } else if b < 0.55 {
                (0.08..0.92).contains(&a).then_some((class, shirt, false))
            } else {
                ((0.15..0.45).contains(&a) || (0.55..0.85).contains(&a))
                    .then_some((class, trousers, false))
            }
        }
        Shape::Post(c) => Some((class, mul(c, 0.85 + 0.3 * a), false)),
        Shape::Lamp => {
            if b > 0.55 && (0.3..0.9).contains(&a) && style.headlights {
                Some((class, [255.0, 230.0, 170.0], true))
            } else {
                Some((class, style.pole, false))
            }
        }
        Shape::SignPlate(c) => {
            let border = !(0.12..0.88).contains(&a) || !(0.12..0.88).contains(&b);
            Some((class, if border { [235.0, 235.0, 235.0] } else { c }, false))
        }
        Shape::LightBox(lit) => {
            let slot = (b * 3.0) as u8;
            let centre = ((a - 0.5).powi(2) + (frac(b * 3.0) - 0.5).powi(2)) < 0.09;
            let colors = [
                [255.0, 40.0, 30.0],
                [255.0, 190.0, 30.0],
                [40.0, 255.0, 90.0],
            ];
            if centre && slot == lit {
                Some((class, colors[slot.min(2) as usize], true))
            } else {
                Some((class, [30.0, 30.0, 30.0], false))
            }
        }
        Shape::Trunk(c) => (0.2..0.8).contains(&a).then_some((class, c, false)),
        Shape::Crown { conifer } => {
            let jitter = hash01(px.0, px.1, bb.seed) * 0.12;
            let inside = if conifer {
                (a - 0.5).abs() < 0.5 * b + 0.03 - jitter * 0.5
            } else {
                let (x, y) = (2.0 * a - 1.0, 2.0 * b - 1.0);
                x * x + y * y < 1.0 - jitter
            };
            if !inside {
                return None;
            }
            let leaf = hash01(px.0 / 2, px.1 / 2, bb.seed ^ 0x3c);
            let shade = 0.25 * b + 0.3 * leaf;
            let c = [
                style.vegetation[0] + (style.vegetation_dark[0] - style.vegetation[0]) * shade,
                style.vegetation[1] + (style.vegetation_dark[1] - style.vegetation[1]) * shade,
                style.vegetation[2] + (style.vegetation_dark[2] - style.vegetation[2]) * shade,
            ];
            Some((class, c, false))
        }
    }
}

fn vehicle_pixel(
    kind: VehicleKind,
    body: Rgb,
    a: f32,
    b: f32,
    style: &Style,
) -> Option<(Rgb, bool)> {
    let glass = [35.0, 45.0, 60.0];
    let tyre = [20.0, 20.0, 22.0];
    let tail = if style.headlights {
        ([255.0, 40.0, 30.0], true)
    } else {
        ([190.0, 20.0, 20.0], false)
    };
    match kind {
        VehicleKind::Car => {
            if b < 0.42 {
                let inset = 0.14 - 0.1 * (b / 0.42);
                if a < inset || a > 1.0 - inset {
                    return None;
                }
                let window = b > 0.08 && a > inset + 0.06 && a < 1.0 - inset - 0.06;
                Some((if window { glass } else { mul(body, 0.85) }, false))
            } else if b < 0.86 {
                if (0.5..0.62).contains(&b) && !(0.14..0.86).contains(&a) {
                    Some(tail)
                } else if (0.62..0.74).contains(&b) && (0.4..0.6).contains(&a) {
                    Some(([220.0, 220.0, 210.0], false))
                } else {
                    Some((mul(body, 1.05 - 0.3 * (b - 0.42)), false))
                }
            } else if !(0.2..0.8).contains(&a) {
                Some((tyre, false))
            } else {
                Some((mul(body, 0.35), false))
            }
        }
        VehicleKind::Truck => {
            if b < 0.72 {
                let seam = (a - 0.5).abs() < 0.015;
                Some((
                    if seam {
                        mul(body, 0.6)
                    } else {
                        mul([210.0, 210.0, 205.0], 1.0 - 0.15 * b)
                    },
                    false,
                ))
            } else if b < 0.85 {
                if !(0.1..0.9).contains(&a) {
                    Some(tail)
                } else {
                    Some((mul(body, 0.8), false))
                }
            } else if !(0.15..0.85).contains(&a) {
                Some((tyre, false))
            } else {
                Some((mul(body, 0.3), false))
            }
        }
        VehicleKind::Bus => {
            if b < 0.08 {
                Some(([240.0, 200.0, 60.0], true))
            } else if b < 0.45 {
                let window = (0.06..0.94).contains(&a);
                Some((if window { glass } else { body }, false))
            } else if b < 0.9 {
                if (0.75..0.85).contains(&b) && !(0.1..0.9).contains(&a) {
                    Some(tail)
                } else {
                    Some((body, false))
                }
            } else if !(0.15..0.85).contains(&a) {
                Some((tyre, false))
            } else {
                Some((mul(body, 0.3), false))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environments;
    use crate::world::{Road, Task};

    fn class_at(out: &FrameBuffers, x: u32, y: u32) -> (u8, u16) {
        (
            out.semantic.get_pixel(x, y).0[0],
            out.instance.get_pixel(x, y).0[0],
        )
    }

    #[test]
    fn obstacle_ahead_is_a_car_instance_in_the_ego_lane() {
        let env = environments::by_name("suburb").expect("env");
        let mut world = World::scenario(&env, Task::Obstacle, 1);
        world.companions.clear();
        world.props.clear();
        world.buildings.clear();
        let obstacle = world.obstacles[0].s;
        let ego = EgoState {
            d: world.obstacle_position(&world.obstacles[0]).1,
            ..world.start_state(obstacle - 12.0)
        };
        let mut r = Renderer::new(64, 128);
        let mut out = FrameBuffers::new(64, 128);
        r.render(&world, &ego, 0, &mut out);
        // The car stands straight ahead: its back's bottom edge projects at
        // v = v_h + f·h / z, z = 12 m − half a car − camera offset.
        let z = 12.0 - 0.5 * crate::world::CAR_LENGTH - Camera::default().forward_offset;
        let v = (r.vh + r.f * Camera::default().height / z) as u32 - 1;
        assert_eq!(
            class_at(&out, 64, v),
            (classes::CAR, classes::instance_id(classes::CAR, 0))
        );
        assert_eq!(class_at(&out, 64, 63).0, classes::ROAD);
        assert_eq!(class_at(&out, 64, 0).0, classes::SKY);
        // Instance ids appear only where the semantic class is car.
        for (s, i) in out.semantic.pixels().zip(out.instance.pixels()) {
            assert_eq!(i.0[0] != 0, s.0[0] == classes::CAR);
        }
    }

    #[test]
    fn a_left_curve_bends_the_road_left_in_the_image() {
        let env = environments::by_name("mountain").expect("env");
        let mut world = World::scenario(&env, Task::Straight, 1);
        world.props.clear();
        world.companions.clear();
        let mut r = Renderer::new(64, 128);
        let mut out = FrameBuffers::new(64, 128);
        let road_centre_column = |out: &FrameBuffers, y: u32| {
            let cols: Vec<u32> = (0..128)
                .filter(|&x| class_at(out, x, y).0 != classes::TERRAIN)
                .collect();
            cols.iter().sum::<u32>() as f32 / cols.len().max(1) as f32
        };
        let mut centres = Vec::new();
        for k in [0.0, 1.0 / 40.0, -1.0 / 40.0] {
            world.road = Road::from_segments(&[(30.0, 0.0), (200.0, k)], 3.0, 0.0);
            let ego = EgoState {
                d: 0.0,
                ..world.start_state(25.0)
            };
            r.render(&world, &ego, 0, &mut out);
            centres.push(road_centre_column(&out, 30));
        }
        assert!(centres[1] < centres[0] - 5.0, "{centres:?}");
        assert!(centres[2] > centres[0] + 5.0, "{centres:?}");
    }
}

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

mod objects;
mod scene;
mod shading;
#[cfg(test)]
mod tests;

use shading::hash;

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

/// `a` wrapped into (−π, π].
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

//! The objects on and beside the road: props and pedestrians as camera-facing billboards,
//! vehicles as boxes with lit sides, all depth-tested against the scene.

use super::shading::*;
use super::*;

impl Renderer {
    pub(super) fn collect_billboards(&mut self, world: &World, ego: &EgoState, pose: &Pose) {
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

    pub(super) fn collect_vehicles(&mut self, world: &World, ego: &EgoState, pose: &Pose) {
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

    pub(super) fn draw_vehicles(&mut self, style: &Style, out: &mut FrameBuffers) {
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

    pub(super) fn draw_billboards(&mut self, style: &Style, out: &mut FrameBuffers) {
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
    pub(super) fn draw_billboard(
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
}

/// Colour of a vehicle's side at `a` (0 back → 1 front) and `b` (0 top → 1
/// bottom), `None` above the body where the cabin is narrower.
pub(super) fn vehicle_side_pixel(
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

/// Colour and class of one pixel of a billboard at normalised coordinates
/// (`a` left→right, `b` top→bottom), `None` where the shape is transparent.
pub(super) fn shape_pixel(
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

pub(super) fn vehicle_pixel(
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

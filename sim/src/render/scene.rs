//! The static scene: per-row ground geometry, sky, ground (road, markings, verges) and the
//! building façades along the road.

use super::shading::*;
use super::*;

impl Renderer {
    pub(super) fn row_geometry(&mut self, world: &World, pose: &Pose, camera_s: f32) {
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

    pub(super) fn sky(&mut self, style: &Style, pose: &Pose, out: &mut FrameBuffers) {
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

    pub(super) fn ground(&mut self, world: &World, out: &mut FrameBuffers) {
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

    pub(super) fn light_at(&self, style: &Style, z: f32, right: f32) -> f32 {
        let mut k = 1.0;
        if style.headlights {
            let q = right / (1.2 + 0.22 * z);
            k += 1.6 * (-z / 16.0).exp() / (1.0 + q * q * q * q) / style.ambient.max(0.1);
        }
        k
    }

    pub(super) fn buildings(
        &mut self,
        world: &World,
        ego: &EgoState,
        pose: &Pose,
        out: &mut FrameBuffers,
    ) {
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
    pub(super) fn quad(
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
}

/// Lit colour of a façade point `t` metres along, `y` metres up.
pub(super) fn building_pixel(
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

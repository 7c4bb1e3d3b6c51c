//! The procedural world: a two-lane road (a curvature profile integrated into a
//! centreline), what stands on and beside it, and the ego car's state.
//!
//! Coordinates: `s` is arc length along the centreline (m), `d` the signed lateral
//! offset from it (m, **positive to the left**). The road has two lanes in the
//! driving direction, `d ∈ [-w, 0]` (the right lane) and `d ∈ [0, w]` (the left
//! lane), with `w` the lane width.
//!
//! Every vehicle that moves **keeps its lane unless a stopped car blocks it**:
//! it changes to the other lane on the approach and stays there. So what the
//! expert does is always visible in one forward camera frame (a stopped car
//! ahead in its lane: change lanes; otherwise: follow the lane it is in), which
//! a camera-to-torque policy, and a painted map, can be labelled from. The
//! older rule (pass, then return to the right lane 8 m past the car) asked the
//! policy to return when the car it passed was already out of view.
//!
//! A world is a pure function of (environment, seed): [`World::generate`] draws a
//! free-running road with the environment's mix of situations (the robot's own
//! data); [`World::scenario`] draws a short road that forces one situation in the
//! environment's style (closed-loop episodes and the balanced evaluation set).

use std::f32::consts::PI;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::environments::{Environment, Rgb, SceneStats};
pub use crate::task::{Task, UnknownTask};

/// Road sampling step (m).
pub const DS: f32 = 0.5;
/// Curvature (1/m) at and above which a curve is a *turn* (radius ≤ 60 m).
pub const TURN_CURVATURE: f32 = 1.0 / 60.0;
/// How far ahead (m) the task rule looks for curvature.
pub const TURN_PREVIEW: f32 = 10.0;
/// An obstacle makes the task `obstacle` from this far ahead of the ego (m)…
pub const OBSTACLE_AHEAD: f32 = 35.0;
/// A lane change around a stopped car starts this far before it (m)…
pub const LANE_CHANGE_START: f32 = 30.0;
/// …and takes this long (m), so it ends 8 m before the car.
pub const LANE_CHANGE_LENGTH: f32 = 22.0;
/// …until the ego is this far past it (m).
pub const OBSTACLE_BEHIND: f32 = 10.0;
/// Length and width of a car (m); trucks and buses are longer.
pub const CAR_LENGTH: f32 = 4.5;
pub const CAR_WIDTH: f32 = 1.8;
/// Wheelbase of the ego's kinematic bicycle (m).
pub const WHEELBASE: f32 = 2.7;

/// The ego car in road coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EgoState {
    /// Arc length along the centreline (m).
    pub s: f32,
    /// Lateral offset from the centreline (m, left positive).
    pub d: f32,
    /// Heading relative to the road tangent (rad, left positive).
    pub heading_error: f32,
    /// Speed (m/s).
    pub speed: f32,
    /// Front wheel angle applied last (rad, left positive).
    pub steer: f32,
}

/// One centreline sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadSample {
    pub x: f32,
    pub y: f32,
    pub heading: f32,
    pub curvature: f32,
}

/// The road: centreline samples every [`DS`] metres.
#[derive(Debug, Clone)]
pub struct Road {
    pub samples: Vec<RoadSample>,
    pub lane_width: f32,
    pub sidewalk_width: f32,
}

impl Road {
    /// Integrates a piecewise-constant curvature profile `(length, curvature)`,
    /// smoothed over 10 m so curves enter along clothoid-like ramps.
    pub fn from_segments(segments: &[(f32, f32)], lane_width: f32, sidewalk_width: f32) -> Road {
        let mut raw: Vec<f32> = segments
            .iter()
            .flat_map(|&(len, k)| std::iter::repeat_n(k, (len / DS).round().max(1.0) as usize))
            .collect();
        if raw.len() < 2 {
            // At least one step of road, so lookups always interpolate.
            raw.resize(2, 0.0);
        }
        let half = (5.0 / DS) as usize;
        let mut prefix = vec![0.0f64; raw.len() + 1];
        for (i, k) in raw.iter().enumerate() {
            prefix[i + 1] = prefix[i] + *k as f64;
        }
        let (mut x, mut y, mut heading) = (0.0f32, 0.0f32, 0.0f32);
        let samples = (0..raw.len())
            .map(|i| {
                let (lo, hi) = (i.saturating_sub(half), (i + half + 1).min(raw.len()));
                let curvature = ((prefix[hi] - prefix[lo]) / (hi - lo) as f64) as f32;
                let sample = RoadSample {
                    x,
                    y,
                    heading,
                    curvature,
                };
                x += DS * heading.cos();
                y += DS * heading.sin();
                heading += DS * curvature;
                sample
            })
            .collect();
        Road {
            samples,
            lane_width,
            sidewalk_width,
        }
    }

    /// Road length (m).
    pub fn length(&self) -> f32 {
        (self.samples.len().saturating_sub(1)) as f32 * DS
    }

    /// Centreline pose at `s` (linear interpolation; straight extrapolation past the ends).
    pub fn pose_at(&self, s: f32) -> RoadSample {
        let n = self.samples.len();
        let f = (s / DS).clamp(0.0, (n - 1) as f32);
        let i = (f as usize).min(n.saturating_sub(2));
        let t = f - i as f32;
        let (a, b) = (self.samples[i], self.samples[(i + 1).min(n - 1)]);
        let mut p = RoadSample {
            x: a.x + (b.x - a.x) * t,
            y: a.y + (b.y - a.y) * t,
            heading: a.heading + (b.heading - a.heading) * t,
            curvature: a.curvature + (b.curvature - a.curvature) * t,
        };
        let beyond = s - f * DS;
        if beyond != 0.0 {
            p.x += beyond * p.heading.cos();
            p.y += beyond * p.heading.sin();
        }
        p
    }

    /// World position of road point (s, d).
    pub fn point(&self, s: f32, d: f32) -> (f32, f32) {
        let p = self.pose_at(s);
        (p.x - d * p.heading.sin(), p.y + d * p.heading.cos())
    }

    /// Largest |curvature| on `[s0, s1]`.
    pub fn max_abs_curvature(&self, s0: f32, s1: f32) -> f32 {
        let n = self.samples.len();
        let i0 = ((s0 / DS).max(0.0) as usize).min(n - 1);
        let i1 = ((s1 / DS).max(0.0) as usize).min(n - 1);
        self.samples[i0..=i1.max(i0)]
            .iter()
            .map(|p| p.curvature.abs())
            .fold(0.0, f32::max)
    }
}

/// One of the road's two lanes in the driving direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Lane {
    Right,
    Left,
}

impl Lane {
    /// The other lane.
    pub fn other(self) -> Lane {
        match self {
            Lane::Right => Lane::Left,
            Lane::Left => Lane::Right,
        }
    }

    /// Lateral offset of the lane's centre (m) on a road with `lane_width`.
    pub fn centre(self, lane_width: f32) -> f32 {
        match self {
            Lane::Right => -0.5 * lane_width,
            Lane::Left => 0.5 * lane_width,
        }
    }
}

/// Vehicle body types (semantic classes car, truck, bus).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum VehicleKind {
    Car,
    Truck,
    Bus,
}

impl VehicleKind {
    /// (length, width, height) in metres.
    pub fn size(self) -> (f32, f32, f32) {
        match self {
            VehicleKind::Car => (CAR_LENGTH, CAR_WIDTH, 1.5),
            VehicleKind::Truck => (8.0, 2.4, 3.4),
            VehicleKind::Bus => (11.0, 2.5, 3.1),
        }
    }

    pub fn class(self) -> u8 {
        match self {
            VehicleKind::Car => crate::classes::CAR,
            VehicleKind::Truck => crate::classes::TRUCK,
            VehicleKind::Bus => crate::classes::BUS,
        }
    }
}

/// A vehicle: either a stopped obstacle (fixed `s`, in `lane`) or a companion
/// that drives with the ego (`s = ego.s + offset`), starting in `lane` and
/// keeping it unless a stopped car blocks it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Vehicle {
    pub kind: VehicleKind,
    /// Obstacles: arc length. Companions: distance ahead of the ego.
    pub s: f32,
    pub color: Rgb,
    /// Obstacles: the lane it stands in. Companions: the lane it starts in.
    pub lane: Lane,
}

/// Things beside the road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum PropKind {
    Tree {
        height: f32,
        crown: f32,
    },
    Pedestrian {
        height: f32,
        shirt: Rgb,
        trousers: Rgb,
    },
    StreetLight {
        height: f32,
    },
    Sign,
    TrafficLight,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Prop {
    pub s: f32,
    pub d: f32,
    pub kind: PropKind,
}

/// A box-shaped building beside the road, façade parallel to the road.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Building {
    pub s0: f32,
    pub s1: f32,
    /// Lateral offset of the façade (signed: left > 0).
    pub d: f32,
    pub depth: f32,
    pub height: f32,
    pub color: Rgb,
    /// Window pitch (m) along the façade and between floors.
    pub window_pitch: f32,
}

/// A complete world: road, vehicles, roadside.
#[derive(Debug, Clone)]
pub struct World {
    pub environment: Environment,
    pub seed: u64,
    pub road: Road,
    /// The lane the ego drives in at the start of the road.
    pub start_lane: Lane,
    /// Stopped cars, sorted by `s`, each in the lane the ego's path is in
    /// when it reaches it (so each one makes the ego change lanes).
    pub obstacles: Vec<Vehicle>,
    pub companions: Vec<Vehicle>,
    pub props: Vec<Prop>,
    pub buildings: Vec<Building>,
}

/// How far a vehicle has moved from its old lane (0) to its new one (1)
/// while changing lanes around a stopped car at `x = s - s_obstacle`
/// (smoothstep over [`LANE_CHANGE_LENGTH`] from [`LANE_CHANGE_START`] before it).
fn lane_change_progress(x: f32) -> f32 {
    let t = ((x + LANE_CHANGE_START) / LANE_CHANGE_LENGTH).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// The random stream of a free-running drive's start lane.
const START_LANE_STREAM: u64 = 7;

/// Deterministic per-(environment, seed) RNG.
pub(crate) fn rng_for(env: &str, seed: u64, stream: u64) -> ChaCha8Rng {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in env.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    rng.set_stream(stream);
    rng
}

fn uniform(rng: &mut ChaCha8Rng, (lo, hi): (f32, f32)) -> f32 {
    if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    }
}

impl World {
    /// A free-running road of about `length` metres with the environment's mix of
    /// situations. The ego starts in either lane, drawn from its own random
    /// stream (so the road and its cars do not depend on it).
    pub fn generate(env: &Environment, seed: u64, length: f32) -> World {
        let start_lane = if rng_for(env.name, seed, START_LANE_STREAM).random::<bool>() {
            Lane::Left
        } else {
            Lane::Right
        };
        World::generate_in(env, seed, length, start_lane)
    }

    /// [`World::generate`] with the ego starting in `start_lane`.
    pub fn generate_in(env: &Environment, seed: u64, length: f32, start_lane: Lane) -> World {
        let mut rng = rng_for(env.name, seed, 0);
        let st = &env.stats;
        let mut segments = vec![(40.0, 0.0)];
        let mut total = 40.0;
        while total < length + 100.0 {
            let seg = if rng.random::<f32>() < st.curve_prob {
                let sharp = rng.random::<f32>() < st.sharp_prob;
                let (radius, angle) = if sharp {
                    (
                        uniform(&mut rng, st.sharp_radius),
                        uniform(&mut rng, (0.9, 1.7)),
                    )
                } else {
                    (
                        uniform(&mut rng, st.gentle_radius),
                        uniform(&mut rng, (0.2, 0.6)),
                    )
                };
                let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                (radius * angle, sign / radius)
            } else {
                (uniform(&mut rng, st.straight_length), 0.0)
            };
            total += seg.0;
            segments.push(seg);
        }
        let road = Road::from_segments(&segments, st.lane_width, st.sidewalk_width);
        // Poisson process with a 50 m minimum gap (room to pass and return).
        // Each stopped car stands in the lane the ego is in by then, so the
        // ego changes lanes at every one.
        let mut obstacles = Vec::new();
        let rate = st.obstacles_per_100m / 100.0;
        let mut s = 60.0;
        let mut lane = start_lane;
        if rate > 0.0 {
            loop {
                s += 50.0 - (1.0 - rng.random::<f32>()).ln() / rate;
                if s > road.length() - 120.0 {
                    break;
                }
                obstacles.push(vehicle(&mut rng, env, s, lane));
                lane = lane.other();
            }
        }
        World::assemble(env, seed, road, start_lane, obstacles, &mut rng)
    }

    /// A short road that forces `task` in this environment's style: a sharp curve
    /// (turn), a stopped car in the ego's lane (obstacle) or a straight road,
    /// with the ego in either lane. The episode runs from
    /// [`World::scenario_span`].0 to .1.
    pub fn scenario(env: &Environment, task: Task, seed: u64) -> World {
        let mut rng = rng_for(env.name, seed, 1 + task as u64);
        let st = &env.stats;
        let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
        let lane = if rng.random::<bool>() {
            Lane::Right
        } else {
            Lane::Left
        };
        let segments = match task {
            Task::Turn => {
                let radius = uniform(&mut rng, st.sharp_radius);
                let angle = uniform(&mut rng, (PI * 0.45, PI * 0.6));
                vec![(35.0, 0.0), (radius * angle, sign / radius), (150.0, 0.0)]
            }
            Task::Obstacle => {
                let radius = uniform(&mut rng, (150.0, 400.0));
                vec![(60.0, 0.0), (100.0, sign / radius), (120.0, 0.0)]
            }
            Task::Straight => vec![(280.0, 0.0)],
        };
        let road = Road::from_segments(&segments, st.lane_width, st.sidewalk_width);
        let obstacles = match task {
            Task::Obstacle => vec![vehicle(&mut rng, env, 70.0, lane)],
            _ => Vec::new(),
        };
        World::assemble(env, seed, road, lane, obstacles, &mut rng)
    }

    /// Start and end arc length of a scenario's closed-loop episode.
    pub fn scenario_span(&self, task: Task) -> (f32, f32) {
        match task {
            Task::Turn => {
                let curve_end = self
                    .road
                    .samples
                    .iter()
                    .rposition(|p| p.curvature.abs() >= TURN_CURVATURE)
                    .map_or(120.0, |i| i as f32 * DS);
                (20.0, curve_end + 10.0)
            }
            Task::Obstacle => (25.0, 100.0),
            Task::Straight => (20.0, 100.0),
        }
    }

    fn assemble(
        env: &Environment,
        seed: u64,
        road: Road,
        start_lane: Lane,
        obstacles: Vec<Vehicle>,
        rng: &mut ChaCha8Rng,
    ) -> World {
        let st = &env.stats;
        let companions = companions(rng, env, st);
        let (props, buildings) = roadside(rng, env, &road);
        World {
            environment: env.clone(),
            seed,
            road,
            start_lane,
            obstacles,
            companions,
            props,
            buildings,
        }
    }

    /// The lateral offset at `s` of a vehicle that starts in `start` and keeps
    /// its lane unless a stopped car blocks it: it changes to the other lane
    /// on the approach to each stopped car in its lane and stays there.
    pub fn keep_lane_path(&self, start: Lane, s: f32) -> f32 {
        let w = self.road.lane_width;
        let mut lane = start;
        for o in &self.obstacles {
            if o.lane != lane {
                continue;
            }
            let progress = lane_change_progress(s - o.s);
            if progress < 1.0 {
                let (from, to) = (lane.centre(w), lane.other().centre(w));
                return from + (to - from) * progress;
            }
            lane = lane.other();
        }
        lane.centre(w)
    }

    /// The path the expert follows: [`World::keep_lane_path`] from the ego's
    /// start lane.
    pub fn lateral_target(&self, s: f32) -> f32 {
        self.keep_lane_path(self.start_lane, s)
    }

    /// The lane the expert's path is in (or changing into) at `s`.
    pub fn ego_lane_at(&self, s: f32) -> Lane {
        if self.lateral_target(s) > 0.0 {
            Lane::Left
        } else {
            Lane::Right
        }
    }

    /// The task type at this ego state. The rule (documented for the dataset):
    /// 1. `obstacle` if a stopped car in the ego lane lies between
    ///    [`OBSTACLE_BEHIND`] m behind and [`OBSTACLE_AHEAD`] m ahead;
    /// 2. else `turn` if the road within [`TURN_PREVIEW`] m ahead has curvature
    ///    ≥ [`TURN_CURVATURE`] (radius ≤ 60 m);
    /// 3. else `straight` (gentle curves included).
    pub fn task_at(&self, ego: &EgoState) -> Task {
        let near_obstacle = self
            .obstacles
            .iter()
            .any(|o| o.s - ego.s <= OBSTACLE_AHEAD && ego.s - o.s <= OBSTACLE_BEHIND);
        if near_obstacle {
            Task::Obstacle
        } else if self.road.max_abs_curvature(ego.s, ego.s + TURN_PREVIEW) >= TURN_CURVATURE {
            Task::Turn
        } else {
            Task::Straight
        }
    }

    /// World position `(s, d)` of a companion when the ego is at `ego_s`.
    pub fn companion_position(&self, v: &Vehicle, ego_s: f32) -> (f32, f32) {
        let s = ego_s + v.s;
        (s, self.keep_lane_path(v.lane, s))
    }

    /// World position `(s, d)` of a stopped car.
    pub fn obstacle_position(&self, v: &Vehicle) -> (f32, f32) {
        (v.s, v.lane.centre(self.road.lane_width))
    }

    /// Whether the ego (a car footprint) overlaps any vehicle.
    pub fn collides(&self, ego: &EgoState) -> bool {
        let hit = |s: f32, d: f32, kind: VehicleKind| {
            let (len, width, _) = kind.size();
            (s - ego.s).abs() < 0.5 * (len + CAR_LENGTH)
                && (d - ego.d).abs() < 0.5 * (width + CAR_WIDTH)
        };
        self.obstacles.iter().any(|o| {
            let (s, d) = self.obstacle_position(o);
            hit(s, d, o.kind)
        }) || self.companions.iter().any(|c| {
            let (s, d) = self.companion_position(c, ego.s);
            hit(s, d, c.kind)
        })
    }

    /// Whether the ego has left the road: its centre 0.3 m beyond the edge line
    /// minus half a car, i.e. a wheel pair is off the asphalt.
    pub fn off_road(&self, ego: &EgoState) -> bool {
        ego.d.abs() > self.road.lane_width - 0.5 * CAR_WIDTH + 0.3
    }

    /// The world as a driver blind to stopped cars takes it at `ego`: no
    /// stopped cars, and its path the centre of the lane `ego` is in. The
    /// expert's torque in it is what a policy answers that keeps its lane
    /// perfectly but never learnt to avoid a stopped car (docs/driving.md,
    /// "What a held-out frame can tell").
    pub fn car_blind(&self, ego: &EgoState) -> World {
        let mut blind = self.clone();
        blind.obstacles.clear();
        blind.start_lane = if ego.d > 0.0 { Lane::Left } else { Lane::Right };
        blind
    }

    /// Whether the ego has left its lane where nothing asks it to: outside an
    /// obstacle situation ([`World::task_at`]), its centre is further from
    /// the expert's path (a lane centre there) than half a lane minus half a
    /// car plus 0.3 m, i.e. a wheel pair is across the lane line, as
    /// [`World::off_road`] draws it at the road's edge. A car that wanders
    /// out of its lane in a corner has failed the corner even where the road
    /// goes on beside it.
    pub fn out_of_lane(&self, ego: &EgoState) -> bool {
        self.task_at(ego) != Task::Obstacle
            && (ego.d - self.lateral_target(ego.s)).abs()
                > 0.5 * self.road.lane_width - 0.5 * CAR_WIDTH + 0.3
    }

    /// The ego state at the start of an episode at `s`, on the expert's path.
    pub fn start_state(&self, s: f32) -> EgoState {
        EgoState {
            s,
            d: self.lateral_target(s),
            heading_error: 0.0,
            speed: self.environment.stats.speed,
            steer: 0.0,
        }
    }

    /// One step of the kinematic bicycle model in road coordinates
    /// (rear-axle reference): ṡ = v cos e / (1 − κ d), ḋ = v sin e,
    /// ė = v tan δ / L − κ ṡ.
    pub fn step(&self, ego: &EgoState, steer: f32, dt: f32) -> EgoState {
        let k = self.road.pose_at(ego.s).curvature;
        let v = ego.speed;
        let s_dot = v * ego.heading_error.cos() / (1.0 - k * ego.d).max(0.1);
        let d_dot = v * ego.heading_error.sin();
        let e_dot = v * steer.tan() / WHEELBASE - k * s_dot;
        EgoState {
            s: ego.s + s_dot * dt,
            d: ego.d + d_dot * dt,
            heading_error: ego.heading_error + e_dot * dt,
            speed: v,
            steer,
        }
    }
}

fn vehicle(rng: &mut ChaCha8Rng, env: &Environment, s: f32, lane: Lane) -> Vehicle {
    let st = &env.stats;
    let r = rng.random::<f32>();
    let kind = if r < st.truck_fraction {
        VehicleKind::Truck
    } else if r < st.truck_fraction + st.bus_fraction {
        VehicleKind::Bus
    } else {
        VehicleKind::Car
    };
    let palette = &env.style.cars;
    Vehicle {
        kind,
        s,
        color: palette[rng.random_range(0..palette.len())],
        lane,
    }
}

/// Companions keep a fixed distance ahead of the ego (40–85 m, 12 m apart)
/// and keep their lanes as the ego does, so they shape the scene (traffic
/// density, occlusion) without ever blocking the expert; a car closer than
/// 40 m in the ego's lane is always a stopped one.
fn companions(rng: &mut ChaCha8Rng, env: &Environment, st: &SceneStats) -> Vec<Vehicle> {
    let mut out: Vec<Vehicle> = Vec::new();
    for _ in 0..st.traffic_cars {
        for _try in 0..20 {
            let lane = if rng.random::<bool>() {
                Lane::Left
            } else {
                Lane::Right
            };
            let ahead = uniform(rng, (40.0, 85.0));
            if out.iter().all(|c| (c.s - ahead).abs() > 12.0) {
                out.push(vehicle(rng, env, ahead, lane));
                break;
            }
        }
    }
    out
}

fn poisson_positions(rng: &mut ChaCha8Rng, per_100m: f32, length: f32) -> Vec<f32> {
    let rate = per_100m / 100.0;
    let mut out = Vec::new();
    if rate <= 0.0 {
        return out;
    }
    let mut s = 0.0;
    loop {
        s -= (1.0 - rng.random::<f32>()).ln() / rate;
        if s >= length {
            return out;
        }
        out.push(s);
    }
}

fn roadside(rng: &mut ChaCha8Rng, env: &Environment, road: &Road) -> (Vec<Prop>, Vec<Building>) {
    let st = &env.stats;
    let sty = &env.style;
    let len = road.length();
    let edge = road.lane_width;
    let sw = road.sidewalk_width;
    let side = |rng: &mut ChaCha8Rng| if rng.random::<bool>() { 1.0 } else { -1.0 };
    let mut props = Vec::new();
    let mut buildings = Vec::new();
    for sign in [1.0f32, -1.0] {
        let mut s = -10.0;
        while s < len {
            let length = uniform(rng, (8.0, 16.0));
            if rng.random::<f32>() < st.building_fraction {
                buildings.push(Building {
                    s0: s,
                    s1: s + length,
                    d: sign * (edge + sw + uniform(rng, st.building_setback)),
                    depth: uniform(rng, (8.0, 14.0)),
                    height: uniform(rng, st.building_height),
                    color: sty.buildings[rng.random_range(0..sty.buildings.len())],
                    window_pitch: uniform(rng, (2.5, 3.5)),
                });
                s += length + uniform(rng, (0.5, 3.0));
            } else {
                s += length;
            }
        }
    }
    for s in poisson_positions(rng, st.trees_per_100m, len) {
        let offset = if sw >= 2.5 {
            edge + 0.7 * sw
        } else {
            edge + sw + uniform(rng, (1.0, 6.0))
        };
        let height = uniform(rng, (4.0, 9.0));
        props.push(Prop {
            s,
            d: side(rng) * offset,
            kind: PropKind::Tree {
                height,
                crown: uniform(rng, (1.2, 2.2)),
            },
        });
    }
    let clothes = [
        [200.0, 40.0, 40.0],
        [40.0, 80.0, 180.0],
        [230.0, 230.0, 220.0],
        [50.0, 50.0, 55.0],
        [220.0, 160.0, 40.0],
        [60.0, 140.0, 70.0],
    ];
    for s in poisson_positions(rng, st.pedestrians_per_100m, len) {
        let offset = if sw > 0.6 {
            edge + uniform(rng, (0.3, sw - 0.3))
        } else {
            edge + uniform(rng, (0.6, 1.5))
        };
        props.push(Prop {
            s,
            d: side(rng) * offset,
            kind: PropKind::Pedestrian {
                height: uniform(rng, (1.55, 1.9)),
                shirt: clothes[rng.random_range(0..clothes.len())],
                trousers: clothes[rng.random_range(0..clothes.len())],
            },
        });
    }
    for s in poisson_positions(rng, st.poles_per_100m, len) {
        props.push(Prop {
            s,
            d: side(rng) * (edge + 0.3),
            kind: PropKind::StreetLight {
                height: uniform(rng, (5.0, 7.0)),
            },
        });
    }
    for s in poisson_positions(rng, st.signs_per_100m, len) {
        let d = if rng.random::<f32>() < 0.8 { -1.0 } else { 1.0 } * (edge + 0.5);
        props.push(Prop {
            s,
            d,
            kind: PropKind::Sign,
        });
    }
    for s in poisson_positions(rng, st.traffic_lights_per_100m, len) {
        props.push(Prop {
            s,
            d: side(rng) * (edge + 0.4),
            kind: PropKind::TrafficLight,
        });
    }
    props.sort_by(|a, b| a.s.total_cmp(&b.s));
    buildings.sort_by(|a, b| a.s0.total_cmp(&b.s0));
    (props, buildings)
}

#[cfg(test)]
mod tests;

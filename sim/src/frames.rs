//! Frames as a robot records them: the expert drives, and every few steps the
//! camera view is rendered and labelled with the expert's torque at that state
//! and the task type of the situation.
//!
//! Recovery data comes from DART-style noise injection (Laskey et al., "DART:
//! Noise Injection for Robust Imitation Learning", CoRL 2017): the *executed*
//! steering is the expert's plus a slowly drifting perturbation, the *label*
//! stays the expert's clean action at the state reached. So the data shows the
//! off-path states a learner drifts into, each labelled with the correction.
//!
//! Side views go further off the path than the noise does: a share of the
//! frames is rendered from a pose beside the one driven, labelled with the
//! expert's action there. It is PilotNet's left and right cameras (Bojarski
//! et al. 2016, "Augmentation"), rendered exactly instead of warped: a shift
//! across the lane and a heading error, and on the approach to a stopped car
//! the pose of a vehicle that began its lane change late, the state a
//! learner that reacts late reaches and the expert's path never visits.
//!
//! DAgger (Ross, Gordon and Bagnell, AISTATS 2011) goes further: a learnt
//! policy drives ([`Recorder::driven_by`]), the expert labels every state it
//! visits, and the frames are aggregated with the expert's own. A robot only
//! ever labels its own states, in its own environment: nothing about privacy
//! changes, and its data islands stay what they are.

use image::RgbImage;

use crate::closed_loop::{Observation, Policy};
use crate::environments::Environment;
use crate::expert::{Expert, steer_from_torque};
use crate::render::{FrameBuffers, InstanceMap, Renderer, SemanticMap};
use crate::world::{EgoState, LANE_CHANGE_LENGTH, LANE_CHANGE_START, Lane, Task, World, rng_for};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// One rendered, labelled frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub rgb: RgbImage,
    pub semantic: SemanticMap,
    pub instance: InstanceMap,
    /// Expert steering torque in [0, 1] (0.5 straight, < 0.5 left).
    pub torque: f32,
    pub task: Task,
    pub ego: EgoState,
    pub environment: String,
}

/// The DART perturbation's default standard deviation (rad).
pub const DEFAULT_STEER_NOISE: f32 = 0.05;
/// Correlation of the perturbation from one 0.1 s step to the next: drifts
/// last about 0.6 s, long enough to move the car off its path.
pub const NOISE_CORRELATION: f32 = 0.85;

/// How frames are recorded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordingConfig {
    pub height: u32,
    pub width: u32,
    /// Simulation step (s).
    pub dt: f32,
    /// Simulation steps between recorded frames.
    pub steps_per_frame: usize,
    /// Stationary standard deviation (rad) of the DART perturbation added to
    /// the executed (never the labelled) steering: an Ornstein–Uhlenbeck
    /// process with correlation [`NOISE_CORRELATION`] per simulation step.
    pub steer_noise: f32,
    /// Road length of one drive before a fresh world is drawn (m).
    pub drive_length: f32,
    /// Share of the recorded frames rendered from a side view
    /// ([`side_view`]) instead of the pose driven; 0 records the driven pose
    /// only.
    pub side_views: f32,
    /// Share of the frames on the approach to a stopped car
    /// ([`approaching_stopped_car`]) rendered from a [`late_view`] instead
    /// (in place of the `side_views` draw there).
    pub late_views: f32,
}

/// The share of side views `parl demo`, `parl experiment` and
/// `parl-client sim generate` record with (docs/driving.md has the
/// measurement that chose it); [`RecordingConfig::default`] records none.
pub const DEFAULT_SIDE_VIEWS: f32 = 0.3;
/// The share of late views on the approach to a stopped car that the same
/// commands record with; [`RecordingConfig::default`] records none.
pub const DEFAULT_LATE_VIEWS: f32 = 0.8;
/// Largest lateral shift of a side view (m) across the lane.
pub const SIDE_VIEW_SHIFT: f32 = 0.8;
/// Largest heading error added in a side view (rad).
pub const SIDE_VIEW_YAW: f32 = 0.1;
/// A stopped car closer than this (m) is not given a late lane change: from
/// there on no steering avoids it.
const SIDE_VIEW_NEAREST_OBSTACLE: f32 = 7.0;

/// Whether `ego` is on the approach to a stopped car in its path, between
/// [`LANE_CHANGE_START`] and [`SIDE_VIEW_NEAREST_OBSTACLE`] before it: where
/// [`late_view`] applies.
pub fn approaching_stopped_car(world: &World, ego: &EgoState) -> bool {
    world.obstacles.iter().any(|o| {
        let ahead = o.s - ego.s;
        (SIDE_VIEW_NEAREST_OBSTACLE..=LANE_CHANGE_START).contains(&ahead)
            && world.ego_lane_at(o.s - LANE_CHANGE_START) == o.lane
    })
}

/// A pose beside `ego` to render a side view from: shifted across the lane
/// by up to [`SIDE_VIEW_SHIFT`] and turned by up to [`SIDE_VIEW_YAW`]; `None`
/// where it would be off the road or inside a car.
pub fn side_view(world: &World, ego: &EgoState, rng: &mut ChaCha8Rng) -> Option<EgoState> {
    shifted(world, ego, 0.0, 0.0, rng)
}

/// A side view on the approach to a stopped car ([`approaching_stopped_car`]):
/// the pose moved and turned to where, and the way, the path would run had
/// the lane change begun up to [`LANE_CHANGE_LENGTH`] later (down to the
/// blocked lane's centre, heading along the road), then shifted and turned
/// as [`side_view`] does.
pub fn late_view(world: &World, ego: &EgoState, rng: &mut ChaCha8Rng) -> Option<EgoState> {
    let lag = rng.random::<f32>() * LANE_CHANGE_LENGTH;
    let path = |s: f32| world.lateral_target(s);
    // The path's heading relative to the road (rad), from its slope over 1 m.
    let heading = |s: f32| (path(s + 0.5) - path(s - 0.5)).atan();
    let offset = path(ego.s - lag) - path(ego.s);
    let turn = heading(ego.s - lag) - heading(ego.s);
    shifted(world, ego, offset, turn, rng)
}

/// `ego` moved across the road by `offset` (m) and turned by `turn` (rad),
/// then by a random shift and heading error of a side view.
fn shifted(
    world: &World,
    ego: &EgoState,
    offset: f32,
    turn: f32,
    rng: &mut ChaCha8Rng,
) -> Option<EgoState> {
    let shift = (rng.random::<f32>() * 2.0 - 1.0) * SIDE_VIEW_SHIFT;
    let yaw = (rng.random::<f32>() * 2.0 - 1.0) * SIDE_VIEW_YAW;
    let view = EgoState {
        d: ego.d + offset + shift,
        heading_error: ego.heading_error + turn + yaw,
        ..*ego
    };
    (!world.off_road(&view) && !world.collides(&view)).then_some(view)
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            height: crate::render::DEFAULT_HEIGHT,
            width: crate::render::DEFAULT_WIDTH,
            dt: 0.1,
            steps_per_frame: 3,
            steer_noise: DEFAULT_STEER_NOISE,
            drive_length: 800.0,
            side_views: 0.0,
            late_views: 0.0,
        }
    }
}

/// Renders the current state into a [`Frame`].
pub(crate) fn capture(
    renderer: &mut Renderer,
    buffers: &mut FrameBuffers,
    world: &World,
    ego: &EgoState,
    noise_seed: u64,
) -> Frame {
    renderer.render(world, ego, noise_seed, buffers);
    Frame {
        rgb: buffers.rgb.clone(),
        semantic: buffers.semantic.clone(),
        instance: buffers.instance.clone(),
        torque: Expert::default().torque(world, ego),
        task: world.task_at(ego),
        ego: *ego,
        environment: world.environment.name.to_string(),
    }
}

/// Who steers while recording, when it is not the expert alone.
struct Driver<'d> {
    /// Sees the camera frame of every simulation step.
    policy: &'d mut dyn Policy,
    /// Probability that the expert steers a step instead (DAgger's β).
    expert_share: f32,
}

impl std::fmt::Debug for Driver<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Driver")
            .field("expert_share", &self.expert_share)
            .finish_non_exhaustive()
    }
}

/// An endless, deterministic stream of frames of one environment: the robot's
/// own data, with the environment's mix of situations.
#[derive(Debug)]
pub struct Recorder<'d> {
    driver: Option<Driver<'d>>,
    env: Environment,
    seed: u64,
    cfg: RecordingConfig,
    renderer: Renderer,
    buffers: FrameBuffers,
    rng: ChaCha8Rng,
    /// Draws the side views, apart from `rng` so that a recording's driving
    /// does not depend on its share of side views.
    side_rng: ChaCha8Rng,
    drive: u64,
    world: World,
    ego: EgoState,
    noise: f32,
    frame: u64,
    /// The lane the first drive starts in; the next ones alternate.
    first_lane: Lane,
}

impl Recorder<'static> {
    /// The expert drives (with the DART perturbation of `cfg`).
    pub fn new(env: &Environment, seed: u64, cfg: RecordingConfig) -> Self {
        Self::with_driver(env, seed, cfg, None)
    }
}

impl<'d> Recorder<'d> {
    /// DAgger: `policy` drives from its camera frames, except that each
    /// simulation step the expert steers instead with probability
    /// `expert_share`; the DART perturbation of `cfg` is added either way and
    /// every frame is labelled with the expert's action. A drive that leaves
    /// the road or hits a car ends there and a fresh road is drawn.
    pub fn driven_by(
        env: &Environment,
        seed: u64,
        cfg: RecordingConfig,
        policy: &'d mut dyn Policy,
        expert_share: f32,
    ) -> Self {
        Self::with_driver(
            env,
            seed,
            cfg,
            Some(Driver {
                policy,
                expert_share: expert_share.clamp(0.0, 1.0),
            }),
        )
    }

    fn with_driver(
        env: &Environment,
        seed: u64,
        cfg: RecordingConfig,
        driver: Option<Driver<'d>>,
    ) -> Self {
        let world = World::generate(env, drive_seed(seed, 0), cfg.drive_length);
        // Drives alternate lanes from the first one's: a robot that meets few
        // stopped cars (which are what moves it across) still drives both
        // lanes, as the closed-loop scenarios start in either.
        let first_lane = world.start_lane;
        let ego = world.start_state(20.0);
        Recorder {
            driver,
            env: env.clone(),
            seed,
            cfg,
            renderer: Renderer::new(cfg.height, cfg.width),
            buffers: FrameBuffers::new(cfg.height, cfg.width),
            rng: rng_for(env.name, seed, 100),
            side_rng: rng_for(env.name, seed, 101),
            drive: 0,
            world,
            ego,
            noise: 0.0,
            frame: 0,
            first_lane,
        }
    }

    fn next_drive(&mut self) {
        self.drive += 1;
        let lane = if self.drive.is_multiple_of(2) {
            self.first_lane
        } else {
            self.first_lane.other()
        };
        self.world = World::generate_in(
            &self.env,
            drive_seed(self.seed, self.drive),
            self.cfg.drive_length,
            lane,
        );
        self.ego = self.world.start_state(20.0);
        self.noise = 0.0;
    }

    fn advance(&mut self) {
        let expert = Expert::default();
        for _ in 0..self.cfg.steps_per_frame {
            // Ornstein–Uhlenbeck noise: slow drifts the expert has to correct.
            // `eps` is uniform with unit variance; the innovation's scale keeps
            // the stationary standard deviation at `steer_noise`.
            let eps: f32 = (self.rng.random::<f32>() * 2.0 - 1.0) * 3f32.sqrt();
            let innovation = (1.0 - NOISE_CORRELATION * NOISE_CORRELATION).sqrt();
            self.noise = NOISE_CORRELATION * self.noise + self.cfg.steer_noise * innovation * eps;
            let expert_steer = expert.steer(&self.world, &self.ego);
            let steer = match &mut self.driver {
                Some(d) if self.rng.random::<f32>() >= d.expert_share => {
                    let noise_seed = drive_seed(self.seed, self.frame) ^ self.rng.random::<u64>();
                    self.renderer
                        .render(&self.world, &self.ego, noise_seed, &mut self.buffers);
                    let obs = Observation {
                        rgb: &self.buffers.rgb,
                        world: &self.world,
                        ego: &self.ego,
                    };
                    steer_from_torque(d.policy.torque(&obs))
                }
                _ => expert_steer,
            } + self.noise;
            self.ego = self.world.step(&self.ego, steer, self.cfg.dt);
            let finished = self.ego.s > self.world.road.length() - 130.0;
            if finished || self.world.off_road(&self.ego) || self.world.collides(&self.ego) {
                self.next_drive();
            }
        }
    }
}

fn drive_seed(seed: u64, drive: u64) -> u64 {
    seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ drive.wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

impl Iterator for Recorder<'_> {
    type Item = Frame;

    fn next(&mut self) -> Option<Frame> {
        self.advance();
        self.frame += 1;
        let noise_seed = drive_seed(self.seed, self.frame) ^ 0x5eed;
        let draw = self.side_rng.random::<f32>();
        let view = if approaching_stopped_car(&self.world, &self.ego) {
            (draw < self.cfg.late_views)
                .then(|| late_view(&self.world, &self.ego, &mut self.side_rng))
                .flatten()
        } else if draw < self.cfg.side_views {
            side_view(&self.world, &self.ego, &mut self.side_rng)
        } else {
            None
        };
        Some(capture(
            &mut self.renderer,
            &mut self.buffers,
            &self.world,
            view.as_ref().unwrap_or(&self.ego),
            noise_seed,
        ))
    }
}

/// `n` frames of `env`'s own data for `seed`.
pub fn record(env: &Environment, seed: u64, n: usize, cfg: RecordingConfig) -> Vec<Frame> {
    Recorder::new(env, seed, cfg).take(n).collect()
}

/// The world seed of scenario number `scenario` of the balanced set drawn
/// with `seed` (its [`World::scenario`] seed, whatever the task): two sets
/// share an episode only where these seeds coincide.
pub fn balanced_scenario_seed(seed: u64, scenario: u64) -> u64 {
    drive_seed(seed, scenario) ^ 0xe7a1
}

/// The random stream of [`balanced_eval_set`]'s late views.
const EVAL_LATE_VIEW_STREAM: u64 = 102;

/// Scenarios [`balanced_eval_set`] tries per task at most.
pub const MAX_BALANCED_SCENARIOS: u64 = 10_000;

/// A balanced evaluation set in `env`'s style: `per_task` frames each of turn,
/// obstacle and straight, drawn from forced scenarios ([`World::scenario`]) with
/// the expert driving. At most 6 frames come from one scenario, spread evenly
/// over the states where the task rule says `task`; for obstacles, over the
/// approach to the stopped car only ([`approaching_stopped_car`]), where the
/// action decides whether the car is passed, and every second of them is a
/// [`late_view`]: the state a policy that reacts late is in. Why: beside and
/// past the car a policy blind to stopped cars acts as the expert does, so
/// over the whole obstacle span it could fail every closed-loop obstacle
/// episode and err on few held-out frames (docs/driving.md, "What a
/// held-out frame can tell").
pub fn balanced_eval_set(
    env: &Environment,
    seed: u64,
    per_task: usize,
    height: u32,
    width: u32,
) -> Vec<Frame> {
    let mut renderer = Renderer::new(height, width);
    let mut buffers = FrameBuffers::new(height, width);
    let expert = Expert::default();
    let dt = 0.1;
    let mut out = Vec::with_capacity(3 * per_task);
    let mut late_rng = rng_for(env.name, seed, EVAL_LATE_VIEW_STREAM);
    for task in Task::ALL {
        let mut taken = 0;
        let mut scenario = 0u64;
        while taken < per_task {
            let world = World::scenario(env, task, balanced_scenario_seed(seed, scenario));
            scenario += 1;
            let (s0, s1) = world.scenario_span(task);
            let mut ego = world.start_state(s0);
            let mut candidates = Vec::new();
            while ego.s < s1 {
                if world.task_at(&ego) == task
                    && (task != Task::Obstacle || approaching_stopped_car(&world, &ego))
                {
                    candidates.push(ego);
                }
                ego = world.step(&ego, expert.steer(&world, &ego), dt);
            }
            let n = candidates.len().min(6).min(per_task - taken);
            for j in 0..n {
                // Evenly spread over the situation (approach, middle, exit).
                let mut ego = candidates[(2 * j + 1) * candidates.len() / (2 * n)];
                if j % 2 == 1 && approaching_stopped_car(&world, &ego) {
                    ego = late_view(&world, &ego, &mut late_rng).unwrap_or(ego);
                }
                let noise_seed = drive_seed(seed ^ scenario, j as u64);
                out.push(capture(
                    &mut renderer,
                    &mut buffers,
                    &world,
                    &ego,
                    noise_seed,
                ));
            }
            taken += n;
            if scenario >= MAX_BALANCED_SCENARIOS {
                // Unreachable by construction (every scenario shows its task);
                // guards against an endless loop should a style ever break that.
                break;
            }
        }
    }
    out
}

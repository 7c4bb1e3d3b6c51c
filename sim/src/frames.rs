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
use crate::world::{EgoState, Task, World, rng_for};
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
    drive: u64,
    world: World,
    ego: EgoState,
    noise: f32,
    frame: u64,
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
        mut driver: Option<Driver<'d>>,
    ) -> Self {
        let world = World::generate(env, drive_seed(seed, 0), cfg.drive_length);
        let ego = world.start_state(20.0);
        if let Some(d) = &mut driver {
            d.policy.reset();
        }
        Recorder {
            driver,
            env: env.clone(),
            seed,
            cfg,
            renderer: Renderer::new(cfg.height, cfg.width),
            buffers: FrameBuffers::new(cfg.height, cfg.width),
            rng: rng_for(env.name, seed, 100),
            drive: 0,
            world,
            ego,
            noise: 0.0,
            frame: 0,
        }
    }

    fn next_drive(&mut self) {
        self.drive += 1;
        self.world = World::generate(
            &self.env,
            drive_seed(self.seed, self.drive),
            self.cfg.drive_length,
        );
        self.ego = self.world.start_state(20.0);
        self.noise = 0.0;
        if let Some(d) = &mut self.driver {
            d.policy.reset();
        }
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
        Some(capture(
            &mut self.renderer,
            &mut self.buffers,
            &self.world,
            &self.ego,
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

/// Scenarios [`balanced_eval_set`] tries per task at most.
pub const MAX_BALANCED_SCENARIOS: u64 = 10_000;

/// A balanced evaluation set in `env`'s style: `per_task` frames each of turn,
/// obstacle and straight, drawn from forced scenarios ([`World::scenario`]) with
/// the expert driving. At most 6 frames come from one scenario, spread evenly
/// over the states where the task rule says `task`.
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
                if world.task_at(&ego) == task {
                    candidates.push(ego);
                }
                ego = world.step(&ego, expert.steer(&world, &ego), dt);
            }
            let n = candidates.len().min(6).min(per_task - taken);
            for j in 0..n {
                // Evenly spread over the situation (approach, middle, exit).
                let ego = candidates[(2 * j + 1) * candidates.len() / (2 * n)];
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

//! Closed-loop evaluation: a policy drives episodes of each task type, and we
//! count failures (lane departure or collision). This is how PARL measures the
//! paper's Table IV ("error % per task type") for its policies.
//!
//! Episodes are forced scenarios ([`World::scenario`]) in the environment's
//! style, so every task type is tested equally often even where the robot's own
//! data rarely shows it. The ego moves by the kinematic bicycle model of
//! [`World::step`] at the environment's speed; the policy only steers.

use image::RgbImage;
use rand::Rng;
use serde::Serialize;

use crate::environments::Environment;
use crate::expert::{Expert, steer_from_torque};
use crate::render::{FrameBuffers, Renderer};
use crate::world::{EgoState, Lane, Task, World, rng_for};

/// What a policy gets each step. Learned policies must use only `rgb` (the
/// camera, as on a real robot); `world` and `ego` are privileged state for
/// reference drivers such as [`ExpertPolicy`].
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub rgb: &'a RgbImage,
    pub world: &'a World,
    pub ego: &'a EgoState,
}

/// A driving policy: camera frame → steering torque in [0, 1]
/// (0.5 straight, < 0.5 left, > 0.5 right; values outside are clamped and
/// non-finite values mean straight).
///
/// Policies are memoryless: a torque is a function of one observation, as
/// PARL's labels are a function of one frame (docs/driving.md), which is
/// what lets [`episodes`] drive many episodes side by side.
pub trait Policy {
    fn torque(&mut self, obs: &Observation<'_>) -> f32;

    /// One torque per observation, in order. [`episodes`] steps all its
    /// episodes in lockstep and asks for their torques at once, so that a
    /// network scores them as one batch; the default answers one by one.
    fn torques(&mut self, obs: &[Observation<'_>]) -> Vec<f32> {
        obs.iter().map(|o| self.torque(o)).collect()
    }
}

/// Any closure from the RGB frame to a torque is a policy (e.g. a neural net).
impl<F: FnMut(&RgbImage) -> f32> Policy for F {
    fn torque(&mut self, obs: &Observation<'_>) -> f32 {
        self(obs.rgb)
    }
}

/// The expert driver as a policy (privileged: reads the world, not the image).
#[derive(Debug, Clone, Copy, Default)]
pub struct ExpertPolicy(pub Expert);

impl Policy for ExpertPolicy {
    fn torque(&mut self, obs: &Observation<'_>) -> f32 {
        self.0.torque(obs.world, obs.ego)
    }
}

/// Always the same torque (0.5 = never steer): the trivial baseline.
#[derive(Debug, Clone, Copy)]
pub struct ConstantPolicy(pub f32);

impl Policy for ConstantPolicy {
    fn torque(&mut self, _obs: &Observation<'_>) -> f32 {
        self.0
    }
}

/// Closed-loop settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ClosedLoopConfig {
    pub episodes_per_task: usize,
    /// Camera resolution the policy sees.
    pub height: u32,
    pub width: u32,
    /// Control period (s).
    pub dt: f32,
    /// Uniform start perturbation: lateral (m) and heading (rad).
    pub start_offset: f32,
    pub start_heading: f32,
}

impl Default for ClosedLoopConfig {
    fn default() -> Self {
        ClosedLoopConfig {
            episodes_per_task: 10,
            height: crate::render::DEFAULT_HEIGHT,
            width: crate::render::DEFAULT_WIDTH,
            dt: 0.1,
            start_offset: 0.2,
            start_heading: 0.01,
        }
    }
}

/// How one episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Completed,
    /// Off the road, or out of its lane where no stopped car asks for it
    /// ([`World::out_of_lane`]), or turned across the road.
    LaneDeparture,
    Collision,
    /// The episode's distance was not covered in twice the nominal time.
    Timeout,
}

/// Results for one task type.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TaskResult {
    pub task: Task,
    pub episodes: usize,
    pub lane_departures: usize,
    pub collisions: usize,
    pub timeouts: usize,
}

impl TaskResult {
    pub fn failures(&self) -> usize {
        self.lane_departures + self.collisions + self.timeouts
    }

    /// Failures / episodes (0 when there were no episodes).
    pub fn failure_rate(&self) -> f32 {
        if self.episodes == 0 {
            0.0
        } else {
            self.failures() as f32 / self.episodes as f32
        }
    }
}

/// Failure rates per task type in one environment.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClosedLoopReport {
    pub environment: String,
    pub seed: u64,
    pub per_task: Vec<TaskResult>,
}

impl ClosedLoopReport {
    pub fn task(&self, task: Task) -> Option<&TaskResult> {
        self.per_task.iter().find(|r| r.task == task)
    }

    pub fn failure_rate(&self, task: Task) -> f32 {
        self.task(task).map_or(0.0, TaskResult::failure_rate)
    }

    /// Failure rate over all episodes.
    pub fn overall_failure_rate(&self) -> f32 {
        let episodes: usize = self.per_task.iter().map(|r| r.episodes).sum();
        let failures: usize = self.per_task.iter().map(TaskResult::failures).sum();
        if episodes == 0 {
            0.0
        } else {
            failures as f32 / episodes as f32
        }
    }
}

/// One closed-loop episode: the scenario it drove and how it ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Episode {
    pub task: Task,
    /// The seed of [`World::scenario`] (rebuild the world to replay it).
    pub world_seed: u64,
    /// The lane the ego started in.
    pub start_lane: Lane,
    /// The ego's start, perturbation included ([`run_episode`] from it in
    /// `World::scenario(env, task, world_seed)` replays the episode).
    pub start: EgoState,
    /// Signed curvature of the road's bend (1/m; 0 on a straight road).
    pub curvature: f32,
    pub outcome: Outcome,
}

/// Runs `cfg.episodes_per_task` episodes of each task type; deterministic for
/// (policy, environment, seed, cfg).
pub fn evaluate(
    policy: &mut dyn Policy,
    env: &Environment,
    seed: u64,
    cfg: &ClosedLoopConfig,
) -> ClosedLoopReport {
    let episodes = episodes(policy, env, seed, cfg);
    let per_task = Task::ALL
        .into_iter()
        .map(|task| {
            let mut result = TaskResult {
                task,
                episodes: 0,
                lane_departures: 0,
                collisions: 0,
                timeouts: 0,
            };
            for e in episodes.iter().filter(|e| e.task == task) {
                result.episodes += 1;
                match e.outcome {
                    Outcome::Completed => {}
                    Outcome::LaneDeparture => result.lane_departures += 1,
                    Outcome::Collision => result.collisions += 1,
                    Outcome::Timeout => result.timeouts += 1,
                }
            }
            result
        })
        .collect();
    ClosedLoopReport {
        environment: env.name.to_string(),
        seed,
        per_task,
    }
}

/// The episodes behind [`evaluate`], one record each, task type by task type.
///
/// Every episode is built first (the same scenarios and start perturbations,
/// drawn in the same order, as driving them one after another), then all of
/// them step in lockstep: each step renders every episode still running and
/// asks the policy for all their torques at once ([`Policy::torques`]). An
/// episode ends exactly as in [`run_episode`].
pub fn episodes(
    policy: &mut dyn Policy,
    env: &Environment,
    seed: u64,
    cfg: &ClosedLoopConfig,
) -> Vec<Episode> {
    let mut rng = rng_for(env.name, seed, 200);
    let mut scenarios = Vec::with_capacity(Task::ALL.len() * cfg.episodes_per_task);
    for task in Task::ALL {
        for episode in 0..cfg.episodes_per_task {
            let world_seed = seed.wrapping_mul(0x2545_f491_4f6c_dd1d) ^ (episode as u64) ^ 0xc105ed;
            let world = World::scenario(env, task, world_seed);
            let mut start = world.start_state(world.scenario_span(task).0);
            start.d += cfg.start_offset * (2.0 * rng.random::<f32>() - 1.0);
            start.heading_error += cfg.start_heading * (2.0 * rng.random::<f32>() - 1.0);
            let curvature = world
                .road
                .samples
                .iter()
                .map(|p| p.curvature)
                .fold(0.0f32, |a, c| if c.abs() > a.abs() { c } else { a });
            scenarios.push((world, start, task, world_seed, curvature));
        }
    }
    let mut drives: Vec<Drive<'_>> = scenarios
        .iter()
        .map(|(world, start, task, ..)| Drive::new(world, *task, *start, cfg))
        .collect();
    let mut renderer = Renderer::new(cfg.height, cfg.width);
    let mut buffers: Vec<FrameBuffers> = drives
        .iter()
        .map(|_| FrameBuffers::new(cfg.height, cfg.width))
        .collect();
    for step in 0.. {
        for drive in &mut drives {
            drive.check(step);
        }
        let running: Vec<usize> = (0..drives.len())
            .filter(|&i| drives[i].outcome.is_none())
            .collect();
        if running.is_empty() {
            break;
        }
        for &i in &running {
            renderer.render(
                drives[i].world,
                &drives[i].ego,
                step as u64,
                &mut buffers[i],
            );
        }
        let observations: Vec<Observation<'_>> = running
            .iter()
            .map(|&i| Observation {
                rgb: &buffers[i].rgb,
                world: drives[i].world,
                ego: &drives[i].ego,
            })
            .collect();
        let torques = policy.torques(&observations);
        for (k, &i) in running.iter().enumerate() {
            // A policy that answers too few torques steers straight.
            let torque = torques.get(k).copied().unwrap_or(f32::NAN);
            drives[i].advance(torque, cfg);
        }
    }
    scenarios
        .iter()
        .zip(&drives)
        .map(
            |((world, start, task, world_seed, curvature), drive)| Episode {
                task: *task,
                world_seed: *world_seed,
                start_lane: world.start_lane,
                start: *start,
                curvature: *curvature,
                outcome: drive.outcome.unwrap_or(Outcome::Timeout),
            },
        )
        .collect()
}

/// One episode being driven: where the ego is and, once decided, how it ended.
struct Drive<'w> {
    world: &'w World,
    ego: EgoState,
    s_end: f32,
    max_steps: usize,
    outcome: Option<Outcome>,
}

impl<'w> Drive<'w> {
    fn new(world: &'w World, task: Task, start: EgoState, cfg: &ClosedLoopConfig) -> Self {
        let (_, s_end) = world.scenario_span(task);
        let nominal_steps = (s_end - start.s) / (start.speed.max(0.1) * cfg.dt);
        Drive {
            world,
            ego: start,
            s_end,
            max_steps: (2.0 * nominal_steps).ceil() as usize + 10,
            outcome: None,
        }
    }

    /// The outcome before control step `step`: the scenario's end reached,
    /// or the step budget spent short of it (`None`: still running).
    fn check(&mut self, step: usize) -> Option<Outcome> {
        if self.outcome.is_none() {
            if self.ego.s >= self.s_end {
                self.outcome = Some(Outcome::Completed);
            } else if step >= self.max_steps {
                self.outcome = Some(Outcome::Timeout);
            }
        }
        self.outcome
    }

    /// Applies one control step's torque and decides a collision or a lane
    /// departure.
    fn advance(&mut self, torque: f32, cfg: &ClosedLoopConfig) {
        self.ego = self
            .world
            .step(&self.ego, steer_from_torque(torque), cfg.dt);
        if self.world.collides(&self.ego) {
            self.outcome = Some(Outcome::Collision);
        } else if self.world.off_road(&self.ego)
            || self.world.out_of_lane(&self.ego)
            || self.ego.heading_error.abs() > 1.2
        {
            self.outcome = Some(Outcome::LaneDeparture);
        }
    }
}

/// Drives one episode from `start` to the end of the scenario's span.
pub fn run_episode(
    policy: &mut dyn Policy,
    world: &World,
    task: Task,
    start: EgoState,
    cfg: &ClosedLoopConfig,
    renderer: &mut Renderer,
    buffers: &mut FrameBuffers,
) -> Outcome {
    let mut drive = Drive::new(world, task, start, cfg);
    let mut step = 0;
    loop {
        if let Some(outcome) = drive.check(step) {
            return outcome;
        }
        renderer.render(world, &drive.ego, step as u64, buffers);
        let obs = Observation {
            rgb: &buffers.rgb,
            world,
            ego: &drive.ego,
        };
        let torque = policy.torque(&obs);
        drive.advance(torque, cfg);
        step += 1;
    }
}

//! Closed loop: the expert drives safely, a policy that never steers does not.

use parl_sim::closed_loop::{ClosedLoopConfig, ConstantPolicy, ExpertPolicy, Outcome, evaluate};
use parl_sim::environments;
use parl_sim::world::Task;

fn cfg() -> ClosedLoopConfig {
    ClosedLoopConfig {
        episodes_per_task: 6,
        height: 16,
        width: 32,
        ..ClosedLoopConfig::default()
    }
}

#[test]
fn expert_passes_every_scenario_type_in_every_environment() {
    for env in environments::all() {
        let report = evaluate(&mut ExpertPolicy::default(), &env, 1, &cfg());
        assert_eq!(report.per_task.len(), 3);
        for t in &report.per_task {
            assert_eq!(t.episodes, 6);
            assert_eq!(t.failures(), 0, "{}: {t:?}", env.name);
        }
    }
}

#[test]
fn never_steering_fails_most_turns_and_obstacles() {
    for env in environments::all() {
        let report = evaluate(&mut ConstantPolicy(0.5), &env, 1, &cfg());
        assert!(report.failure_rate(Task::Turn) >= 0.8, "{report:?}");
        assert!(report.failure_rate(Task::Obstacle) >= 0.8, "{report:?}");
        assert!(report.failure_rate(Task::Straight) <= 0.2, "{report:?}");
    }
}

#[test]
fn drifting_out_of_the_lane_in_a_corner_fails_it_while_still_on_the_road() {
    use parl_sim::closed_loop::{Observation, Policy, run_episode};
    use parl_sim::expert::{Expert, torque_from_steer};
    use parl_sim::render::{FrameBuffers, Renderer};
    use parl_sim::world::World;

    /// Steers a share of what the expert would: it under-steers every corner.
    struct UnderSteer(f32);
    impl Policy for UnderSteer {
        fn torque(&mut self, obs: &Observation<'_>) -> f32 {
            torque_from_steer(self.0 * Expert::default().steer(obs.world, obs.ego))
        }
    }
    let env = environments::by_name("downtown").expect("env");
    let cfg = cfg();
    let (mut renderer, mut buffers) = (Renderer::new(16, 32), FrameBuffers::new(16, 32));
    let mut departures = 0;
    for seed in 0..8 {
        let world = World::scenario(&env, Task::Turn, seed);
        let start = world.start_state(world.scenario_span(Task::Turn).0);
        // In the lane on the inside of the bend, under-steering carries the
        // car across the centre line onto the other lane, still on the road.
        let mut ego = start;
        let (mut out_of_lane, mut off_road) = (false, false);
        while ego.s < world.scenario_span(Task::Turn).1 && !off_road {
            let steer = 0.4 * Expert::default().steer(&world, &ego);
            ego = world.step(&ego, steer, cfg.dt);
            out_of_lane |= world.out_of_lane(&ego);
            off_road |= world.off_road(&ego);
        }
        let outcome = run_episode(
            &mut UnderSteer(0.4),
            &world,
            Task::Turn,
            start,
            &cfg,
            &mut renderer,
            &mut buffers,
        );
        assert_eq!(
            outcome == Outcome::LaneDeparture,
            out_of_lane || off_road,
            "seed {seed}"
        );
        departures += usize::from(out_of_lane && !off_road);
    }
    assert!(
        departures >= 2,
        "{departures} of 8 under-steered corners left the lane on the road"
    );
}

#[test]
fn the_expert_changing_lanes_for_a_stopped_car_is_not_a_lane_departure() {
    use parl_sim::expert::Expert;
    use parl_sim::world::World;
    for env in environments::all() {
        for seed in 0..4 {
            let world = World::scenario(&env, Task::Obstacle, seed);
            let (s0, s1) = world.scenario_span(Task::Obstacle);
            let mut ego = world.start_state(s0);
            let mut lanes = std::collections::HashSet::new();
            while ego.s < s1 {
                assert!(
                    !world.out_of_lane(&ego),
                    "{} seed {seed} at s {}",
                    env.name,
                    ego.s
                );
                lanes.insert(ego.d > 0.0);
                ego = world.step(&ego, Expert::default().steer(&world, &ego), 0.1);
            }
            assert_eq!(
                lanes.len(),
                2,
                "{} seed {seed}: the expert changed lanes",
                env.name
            );
        }
    }
}

#[test]
fn evaluation_is_deterministic_and_takes_camera_closures() {
    let env = environments::by_name("harbour").expect("env");
    // A camera-only policy: steer towards the brighter half of the lower image.
    let mut camera_policy = |rgb: &image::RgbImage| {
        let (w, h) = rgb.dimensions();
        let half = |x0: u32, x1: u32| -> f32 {
            (h / 2..h)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .map(|(x, y)| rgb.get_pixel(x, y).0[0] as f32)
                .sum()
        };
        if half(0, w / 2) > half(w / 2, w) {
            0.45
        } else {
            0.55
        }
    };
    let a = evaluate(&mut camera_policy, &env, 3, &cfg());
    let b = evaluate(&mut camera_policy, &env, 3, &cfg());
    assert_eq!(a, b);
    let c = evaluate(&mut ConstantPolicy(0.5), &env, 3, &cfg());
    assert_ne!(a, c);
}

#[test]
fn episode_records_add_up_to_the_report_and_start_in_both_lanes() {
    use parl_sim::closed_loop::episodes;
    use parl_sim::world::Lane;
    let env = environments::by_name("downtown").expect("env");
    let mut never_steers = ConstantPolicy(0.5);
    let report = evaluate(&mut never_steers, &env, 2, &cfg());
    let records = episodes(&mut never_steers, &env, 2, &cfg());
    assert_eq!(records.len(), 3 * cfg().episodes_per_task);
    for t in &report.per_task {
        let of_task: Vec<_> = records.iter().filter(|e| e.task == t.task).collect();
        assert_eq!(of_task.len(), t.episodes);
        let failed = of_task
            .iter()
            .filter(|e| e.outcome != Outcome::Completed)
            .count();
        assert_eq!(failed, t.failures(), "{:?}", t.task);
    }
    let obstacle_lanes: std::collections::HashSet<Lane> = records
        .iter()
        .filter(|e| e.task == Task::Obstacle)
        .map(|e| e.start_lane)
        .collect();
    assert_eq!(obstacle_lanes.len(), 2, "{records:?}");
    // A turn scenario bends; a straight one does not.
    assert!(
        records
            .iter()
            .filter(|e| e.task == Task::Turn)
            .all(|e| e.curvature != 0.0)
    );
    assert!(
        records
            .iter()
            .filter(|e| e.task == Task::Straight)
            .all(|e| e.curvature == 0.0)
    );
}

/// The expert, except on frames whose pixel sum is a multiple of
/// [`JOLT_EVERY`], where it jolts left ([`JOLT`]): each torque depends on
/// the episode's own frame, and some episodes fail. Records how many
/// observations each call of `torques` carried.
struct BrightSide {
    batches: Vec<usize>,
}

const JOLT_EVERY: u64 = 4;
/// The jolt's torque: a hard left, not full lock.
const JOLT: f32 = 0.3;

impl BrightSide {
    fn steer(obs: &parl_sim::closed_loop::Observation<'_>) -> f32 {
        use parl_sim::closed_loop::Policy;
        let sum: u64 = obs.rgb.as_raw().iter().map(|&v| u64::from(v)).sum();
        if sum.is_multiple_of(JOLT_EVERY) {
            JOLT
        } else {
            ExpertPolicy::default().torque(obs)
        }
    }
}

impl parl_sim::closed_loop::Policy for BrightSide {
    fn torque(&mut self, obs: &parl_sim::closed_loop::Observation<'_>) -> f32 {
        Self::steer(obs)
    }

    fn torques(&mut self, obs: &[parl_sim::closed_loop::Observation<'_>]) -> Vec<f32> {
        self.batches.push(obs.len());
        obs.iter().map(Self::steer).collect()
    }
}

#[test]
fn lockstep_episodes_end_as_each_episode_driven_alone() {
    use parl_sim::closed_loop::{episodes, run_episode};
    use parl_sim::render::{FrameBuffers, Renderer};
    use parl_sim::world::World;
    let cfg = cfg();
    for name in ["suburb", "downtown"] {
        let env = environments::by_name(name).expect("env");
        let mut policy = BrightSide {
            batches: Vec::new(),
        };
        let records = episodes(&mut policy, &env, 4, &cfg);
        // Every episode runs in the first step, so the first batch holds all.
        assert_eq!(policy.batches.first(), Some(&records.len()));
        assert!(policy.batches.windows(2).all(|w| w[1] <= w[0]));
        let mut renderer = Renderer::new(cfg.height, cfg.width);
        let mut buffers = FrameBuffers::new(cfg.height, cfg.width);
        for e in &records {
            let world = World::scenario(&env, e.task, e.world_seed);
            let alone = run_episode(
                &mut policy,
                &world,
                e.task,
                e.start,
                &cfg,
                &mut renderer,
                &mut buffers,
            );
            assert_eq!(alone, e.outcome, "{name}: {e:?}");
        }
        // Both outcomes occur, so the comparison is not of trivial episodes.
        assert!(records.iter().any(|e| e.outcome == Outcome::Completed));
        assert!(records.iter().any(|e| e.outcome != Outcome::Completed));
    }
}

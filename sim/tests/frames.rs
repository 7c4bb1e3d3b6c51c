//! Frames, maps and labels as the rest of PARL relies on them.

use std::collections::HashMap;

use parl_sim::classes;
use parl_sim::environments;
use parl_sim::frames::{Frame, RecordingConfig, balanced_eval_set, record};
use parl_sim::world::Task;

fn small() -> RecordingConfig {
    RecordingConfig {
        height: 32,
        width: 64,
        ..RecordingConfig::default()
    }
}

#[test]
fn same_seed_same_frames_other_seed_other_frames() {
    let env = environments::by_name("downtown").expect("env");
    let a = record(&env, 11, 4, small());
    let b = record(&env, 11, 4, small());
    let c = record(&env, 12, 4, small());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.rgb, y.rgb);
        assert_eq!(x.semantic, y.semantic);
        assert_eq!(x.instance, y.instance);
        assert_eq!(x.torque, y.torque);
        assert_eq!(x.task, y.task);
    }
    assert_ne!(a[3].rgb, c[3].rgb);
}

fn check_maps(f: &Frame) {
    let (w, h) = f.rgb.dimensions();
    assert_eq!(f.semantic.dimensions(), (w, h));
    assert_eq!(f.instance.dimensions(), (w, h));
    for (sem, inst) in f.semantic.pixels().zip(f.instance.pixels()) {
        let (sem, inst) = (sem.0[0], inst.0[0]);
        assert!(classes::is_valid(sem), "class {sem}");
        if inst != 0 {
            assert!(classes::is_valid_instance(inst), "instance {inst}");
            assert_eq!(
                classes::instance_class(inst),
                Some(sem),
                "instance {inst} on class {sem}"
            );
        } else {
            assert!(
                !classes::is_thing(sem),
                "thing class {sem} without instance"
            );
        }
    }
    assert!((0.0..=1.0).contains(&f.torque));
}

#[test]
fn maps_match_the_frame_and_every_instance_pixel_is_a_thing() {
    let mut instances_seen = 0;
    for env in environments::all() {
        for (h, w) in [(32, 64), (64, 128)] {
            for f in balanced_eval_set(&env, 5, 3, h, w) {
                check_maps(&f);
                instances_seen += f.instance.pixels().filter(|p| p.0[0] != 0).count();
            }
        }
    }
    assert!(instances_seen > 100, "scenes contain cars and people");
}

#[test]
fn the_road_is_below_the_sky() {
    let env = environments::by_name("suburb").expect("env");
    let f = &balanced_eval_set(&env, 2, 1, 64, 128)[2];
    assert_eq!(f.task, Task::Straight);
    let at = |x, y| f.semantic.get_pixel(x, y).0[0];
    assert_eq!(at(64, 63), classes::ROAD);
    assert_eq!(at(64, 2), classes::SKY);
}

#[test]
fn balanced_eval_set_has_equal_task_counts() {
    for env in environments::all() {
        let frames = balanced_eval_set(&env, 9, 4, 16, 32);
        let mut counts: HashMap<Task, usize> = HashMap::new();
        for f in &frames {
            *counts.entry(f.task).or_default() += 1;
            assert_eq!(f.environment, env.name);
        }
        assert_eq!(frames.len(), 12);
        for t in Task::ALL {
            assert_eq!(counts.get(&t), Some(&4), "{} {t}", env.name);
        }
    }
}

#[test]
fn turn_frames_steer_and_straight_frames_do_not() {
    let env = environments::by_name("mountain").expect("env");
    let frames = balanced_eval_set(&env, 3, 6, 16, 32);
    let mean_dev = |t: Task| {
        let v: Vec<f32> = frames
            .iter()
            .filter(|f| f.task == t)
            .map(|f| (f.torque - 0.5).abs())
            .collect();
        v.iter().sum::<f32>() / v.len() as f32
    };
    assert!(mean_dev(Task::Turn) > 0.05, "turn {}", mean_dev(Task::Turn));
    assert!(
        mean_dev(Task::Straight) < 0.03,
        "straight {}",
        mean_dev(Task::Straight)
    );
}

/// Each environment's own data lacks what a peer has (the situation of the
/// paper's Table IV), and environments look different.
#[test]
fn environments_differ_in_mix_of_situations_and_style() {
    let cfg = RecordingConfig {
        height: 16,
        width: 32,
        ..RecordingConfig::default()
    };
    let mut share: HashMap<(&str, Task), f32> = HashMap::new();
    let mut mean_rgb: Vec<[f32; 3]> = Vec::new();
    for env in environments::all() {
        let frames = record(&env, 1, 400, cfg);
        let mut m = [0.0f32; 3];
        for f in &frames {
            *share.entry((env.name, f.task)).or_default() += 1.0 / frames.len() as f32;
            for p in f.rgb.pixels() {
                for (acc, v) in m.iter_mut().zip(p.0) {
                    *acc += v as f32 / (frames.len() * 512) as f32;
                }
            }
        }
        mean_rgb.push(m);
    }
    let s = |e, t| share.get(&(e, t)).copied().unwrap_or(0.0);
    let others_max = |e: &str, t| {
        environments::ENVIRONMENT_NAMES
            .iter()
            .filter(|n| **n != e)
            .map(|n| s(n, t))
            .fold(0.0, f32::max)
    };
    assert!(
        s("suburb", Task::Obstacle) * 3.0 < others_max("suburb", Task::Obstacle),
        "{share:?}"
    );
    assert!(
        s("downtown", Task::Turn) * 3.0 < others_max("downtown", Task::Turn),
        "{share:?}"
    );
    assert!(
        s("mountain", Task::Straight) * 2.0 < others_max("mountain", Task::Straight),
        "{share:?}"
    );
    for i in 0..mean_rgb.len() {
        for j in 0..i {
            let dist: f32 = (0..3)
                .map(|c| (mean_rgb[i][c] - mean_rgb[j][c]).abs())
                .sum();
            assert!(
                dist > 15.0,
                "environments {i} and {j} look alike: {mean_rgb:?}"
            );
        }
    }
}

#[test]
fn turn_labels_steer_into_the_curve() {
    let (mut agree, mut total) = (0, 0);
    for env in environments::all() {
        let frames = balanced_eval_set(&env, 21, 6, 16, 32);
        for f in frames.iter().filter(|f| f.task == Task::Turn) {
            // Far ahead (row 8 of 16, just below the horizon) the road lies on
            // the side the curve bends to; the expert must steer that way.
            let w = f.rgb.width();
            let road_cols: Vec<u32> = (0..w)
                .filter(|&x| {
                    let c = f.semantic.get_pixel(x, 8).0[0];
                    c == classes::ROAD || c == classes::LANE_MARKING
                })
                .collect();
            if road_cols.is_empty() || (f.torque - 0.5).abs() < 0.03 {
                continue;
            }
            let centre = road_cols.iter().sum::<u32>() as f32 / road_cols.len() as f32;
            let road_left = centre < 0.5 * w as f32;
            total += 1;
            if road_left == (f.torque < 0.5) {
                agree += 1;
            }
        }
    }
    assert!(
        total >= 20,
        "too few turn frames with a visible road: {total}"
    );
    assert!(
        agree as f32 >= 0.8 * total as f32,
        "{agree}/{total} turn labels steer towards the road ahead"
    );
}

#[test]
fn side_views_keep_the_drive_and_label_the_pose_they_show() {
    let env = environments::by_name("downtown").expect("env");
    let plain = record(&env, 5, 80, small());
    let side_cfg = RecordingConfig {
        side_views: 0.5,
        late_views: 1.0,
        ..small()
    };
    let side = record(&env, 5, 80, side_cfg);
    let mut moved = 0;
    for (p, s) in plain.iter().zip(&side) {
        // The same drive: only where the camera stands differs.
        assert_eq!(p.ego.s, s.ego.s);
        assert_eq!(p.task, s.task);
        if p.ego.d != s.ego.d || p.ego.heading_error != s.ego.heading_error {
            moved += 1;
        }
    }
    assert!((15..=65).contains(&moved), "{moved} of 80 side views");
}

#[test]
fn a_late_view_before_a_stopped_car_stands_in_the_blocked_lane_and_steers_out() {
    use parl_sim::expert::Expert;
    use parl_sim::frames::{SIDE_VIEW_SHIFT, approaching_stopped_car, late_view, side_view};
    use parl_sim::world::World;
    use rand::SeedableRng;

    let env = environments::by_name("harbour").expect("env");
    let world = World::scenario(&env, Task::Obstacle, 3);
    let car = world.obstacles[0];
    let ego = world.start_state(car.s - 16.0);
    assert!(approaching_stopped_car(&world, &ego));
    assert!(!approaching_stopped_car(
        &world,
        &world.start_state(car.s - 40.0)
    ));
    let blocked = car.lane.centre(world.road.lane_width);
    let expert = Expert::default();
    let on_path = expert.steer(&world, &ego);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut nearest = f32::INFINITY;
    let mut harder = 0;
    for _ in 0..200 {
        let Some(view) = late_view(&world, &ego, &mut rng) else {
            continue;
        };
        assert!(!world.off_road(&view) && !world.collides(&view));
        nearest = nearest.min((view.d - blocked).abs());
        // Nearer the blocked lane than the path, the expert steers harder
        // out of it, the same way.
        if (view.d - blocked).abs() < (ego.d - blocked).abs() - SIDE_VIEW_SHIFT {
            let at_view = expert.steer(&world, &view);
            assert_eq!(at_view.signum(), on_path.signum(), "{at_view} vs {on_path}");
            harder += usize::from(at_view.abs() > on_path.abs());
        }
    }
    // Beyond the shift alone: some views stand in the blocked lane itself.
    assert!((ego.d - blocked).abs() > SIDE_VIEW_SHIFT + 0.5);
    assert!(
        nearest < 0.5,
        "nearest view {nearest} m from the blocked lane"
    );
    assert!(harder > 20, "{harder} views steer harder than the path");

    // Elsewhere a side view is only shifted.
    let open = World::scenario(&env, Task::Straight, 3);
    let ego = open.start_state(60.0);
    for _ in 0..50 {
        if let Some(view) = side_view(&open, &ego, &mut rng) {
            assert!((view.d - ego.d).abs() <= SIDE_VIEW_SHIFT + 1e-4);
        }
    }
}

#[test]
fn a_robot_that_meets_no_stopped_car_still_drives_both_lanes() {
    use parl_sim::world::Lane;
    // Suburb's stopped cars are rare; short drives make many of them.
    let env = environments::by_name("suburb").expect("env");
    let cfg = RecordingConfig {
        drive_length: 150.0,
        ..small()
    };
    let frames = record(&env, 3, 200, cfg);
    let width = 3.5;
    let left = frames
        .iter()
        .filter(|f| f.ego.d > 0.5 * width / 2.0)
        .count();
    let right = frames
        .iter()
        .filter(|f| f.ego.d < -0.5 * width / 2.0)
        .count();
    assert!(
        left > 50 && right > 50,
        "left lane {left}, right lane {right} of 200 frames"
    );
    // A free-running road starts in the lane asked for, and its first stopped
    // car stands there.
    for lane in [Lane::Left, Lane::Right] {
        let world = parl_sim::world::World::generate_in(&env, 9, 3000.0, lane);
        assert_eq!(world.start_lane, lane);
        if let Some(first) = world.obstacles.first() {
            assert_eq!(first.lane, lane);
        }
    }
}

#[test]
fn held_out_obstacle_frames_are_the_approach_where_a_car_blind_policy_errs() {
    // Obstacle frames come from the approach to the stopped car, half of them
    // late views in the blocked lane with the car ahead: a policy that keeps
    // its lane perfectly but never reacts to the car errs (by more than the
    // 0.1 threshold) on most of them, not only on the few frames of the
    // expert's own manoeuvre.
    use parl_sim::expert::Expert;
    use parl_sim::frames::{approaching_stopped_car, balanced_scenario_seed};
    use parl_sim::world::World;
    for name in ["suburb", "downtown"] {
        let env = environments::by_name(name).expect("env");
        let frames = balanced_eval_set(&env, 4, 24, 16, 32);
        let obstacle: Vec<&Frame> = frames.iter().filter(|f| f.task == Task::Obstacle).collect();
        assert_eq!(obstacle.len(), 24);
        let mut blind_errs = 0;
        // Six frames a scenario, scenario by scenario (every one shows a car).
        for (k, f) in obstacle.iter().enumerate() {
            let world = World::scenario(
                &env,
                Task::Obstacle,
                balanced_scenario_seed(4, (k / 6) as u64),
            );
            assert!(
                approaching_stopped_car(&world, &f.ego),
                "{name}: frame {k} at s {}",
                f.ego.s
            );
            let blind = Expert::default().torque(&world.car_blind(&f.ego), &f.ego);
            blind_errs += usize::from((blind - f.torque).abs() > 0.1);
        }
        assert!(
            blind_errs >= 14,
            "{name}: a car-blind policy errs on {blind_errs} of 24"
        );
    }
}

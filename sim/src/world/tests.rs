use super::*;
use crate::environments;

#[test]
fn same_seed_same_world_different_seed_different_world() {
    let env = environments::by_name("suburb").expect("env");
    let a = World::generate(&env, 7, 500.0);
    let b = World::generate(&env, 7, 500.0);
    let c = World::generate(&env, 8, 500.0);
    assert_eq!(a.road.samples, b.road.samples);
    assert_eq!(a.props, b.props);
    assert_ne!(a.road.samples, c.road.samples);
}

#[test]
fn an_empty_profile_is_a_short_straight_road() {
    let road = Road::from_segments(&[], 3.5, 0.0);
    assert_eq!(road.pose_at(10.0).x, 10.0);
    assert_eq!(road.max_abs_curvature(0.0, 5.0), 0.0);
}

#[test]
fn road_integrates_a_quarter_circle() {
    let r = 40.0;
    let road = Road::from_segments(&[(r * PI / 2.0, 1.0 / r), (20.0, 0.0)], 3.5, 0.0);
    let end = road.pose_at(r * PI / 2.0 + 20.0);
    assert!(
        (end.heading - PI / 2.0).abs() < 0.02,
        "heading {}",
        end.heading
    );
    assert!(
        (end.x - r).abs() < 1.5 && (end.y - (r + 20.0)).abs() < 1.5,
        "{end:?}"
    );
}

#[test]
fn task_rule_follows_the_situation() {
    for env in environments::all() {
        for task in Task::ALL {
            let w = World::scenario(&env, task, 3);
            let (s0, s1) = w.scenario_span(task);
            let tasks: Vec<Task> = (0..20)
                .map(|i| w.task_at(&w.start_state(s0 + (s1 - s0) * i as f32 / 19.0)))
                .collect();
            assert!(tasks.contains(&task), "{} {task}: {tasks:?}", env.name);
            if task == Task::Straight {
                assert!(tasks.iter().all(|t| *t == Task::Straight));
            }
        }
    }
}

#[test]
fn every_stopped_car_blocks_the_ego_path_and_no_vehicle_drives_through_one() {
    for env in environments::all() {
        // Mountain's stopped cars are rare (0.03 per 100 m): take the first
        // of a few roads that has one.
        let w = (11..31)
            .map(|seed| World::generate(&env, seed, 3000.0))
            .find(|w| !w.obstacles.is_empty())
            .unwrap_or_else(|| panic!("{}: no stopped car on 20 roads of 3 km", env.name));
        for o in &w.obstacles {
            let (_, d) = w.obstacle_position(o);
            // On the approach the ego is in the car's lane, beside it in the other.
            let approach = w.lateral_target(o.s - LANE_CHANGE_START - 1.0);
            assert!((approach - d).abs() < 1e-4, "{}: {o:?}", env.name);
            assert!((w.lateral_target(o.s) + d).abs() < 1e-4);
            assert_eq!(w.ego_lane_at(o.s), o.lane.other());
        }
        // Companions (at every offset from the ego) pass stopped cars too.
        for c in &w.companions {
            let mut s = 0.0;
            while s < w.road.length() {
                let (cs, cd) = w.companion_position(c, s);
                for o in &w.obstacles {
                    let (os, od) = w.obstacle_position(o);
                    let overlap = (cs - os).abs() < 0.5 * (c.kind.size().0 + o.kind.size().0)
                        && (cd - od).abs() < 0.5 * (c.kind.size().1 + o.kind.size().1);
                    assert!(!overlap, "{}: {c:?} meets {o:?} at ego s {s}", env.name);
                }
                s += 1.0;
            }
        }
    }
}

#[test]
fn bicycle_model_follows_a_curve_with_the_matching_steer() {
    let r = 30.0;
    let road = Road::from_segments(&[(5.0, 1.0 / r), (200.0, 1.0 / r)], 3.5, 0.0);
    let env = environments::by_name("suburb").expect("env");
    let mut w = World::generate(&env, 1, 100.0);
    w.road = road;
    w.obstacles.clear();
    let mut ego = EgoState {
        s: 10.0,
        d: 0.0,
        heading_error: 0.0,
        speed: 8.0,
        steer: 0.0,
    };
    for _ in 0..50 {
        ego = w.step(&ego, (WHEELBASE / r).atan(), 0.05);
    }
    assert!(
        ego.d.abs() < 0.05 && ego.heading_error.abs() < 0.01,
        "{ego:?}"
    );
    assert!((ego.s - 30.0).abs() < 0.2);
}

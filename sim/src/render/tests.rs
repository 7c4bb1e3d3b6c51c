//! Rendered maps against the scene: instances where the world puts them, curves bending the
//! road the right way.

use super::*;
use crate::environments;
use crate::world::{Road, Task};

/// A scenario of `env` without companions and props (what the tests look at
/// stays in sight).
fn bare_world(env: &str, task: Task) -> World {
    let env = environments::by_name(env).expect("env");
    let mut world = World::scenario(&env, task, 1);
    world.companions.clear();
    world.props.clear();
    world
}

fn class_at(out: &FrameBuffers, x: u32, y: u32) -> (u8, u16) {
    (
        out.semantic.get_pixel(x, y).0[0],
        out.instance.get_pixel(x, y).0[0],
    )
}

#[test]
fn obstacle_ahead_is_a_car_instance_in_the_ego_lane() {
    let mut world = bare_world("suburb", Task::Obstacle);
    world.buildings.clear();
    let obstacle = world.obstacles[0].s;
    let ego = EgoState {
        d: world.obstacle_position(&world.obstacles[0]).1,
        ..world.start_state(obstacle - 12.0)
    };
    let mut r = Renderer::new(64, 128);
    let mut out = FrameBuffers::new(64, 128);
    r.render(&world, &ego, 0, &mut out);
    // The car stands straight ahead: its back's bottom edge projects at
    // v = v_h + f·h / z, z = 12 m − half a car − camera offset.
    let z = 12.0 - 0.5 * crate::world::CAR_LENGTH - Camera::default().forward_offset;
    let v = (r.vh + r.f * Camera::default().height / z) as u32 - 1;
    assert_eq!(
        class_at(&out, 64, v),
        (classes::CAR, classes::instance_id(classes::CAR, 0))
    );
    assert_eq!(class_at(&out, 64, 63).0, classes::ROAD);
    assert_eq!(class_at(&out, 64, 0).0, classes::SKY);
    // Instance ids appear only where the semantic class is car.
    for (s, i) in out.semantic.pixels().zip(out.instance.pixels()) {
        assert_eq!(i.0[0] != 0, s.0[0] == classes::CAR);
    }
}

#[test]
fn a_left_curve_bends_the_road_left_in_the_image() {
    let mut world = bare_world("mountain", Task::Straight);
    let mut r = Renderer::new(64, 128);
    let mut out = FrameBuffers::new(64, 128);
    let road_centre_column = |out: &FrameBuffers, y: u32| {
        let cols: Vec<u32> = (0..128)
            .filter(|&x| class_at(out, x, y).0 != classes::TERRAIN)
            .collect();
        cols.iter().sum::<u32>() as f32 / cols.len().max(1) as f32
    };
    let mut centres = Vec::new();
    for k in [0.0, 1.0 / 40.0, -1.0 / 40.0] {
        world.road = Road::from_segments(&[(30.0, 0.0), (200.0, k)], 3.0, 0.0);
        let ego = EgoState {
            d: 0.0,
            ..world.start_state(25.0)
        };
        r.render(&world, &ego, 0, &mut out);
        centres.push(road_centre_column(&out, 30));
    }
    assert!(centres[1] < centres[0] - 5.0, "{centres:?}");
    assert!(centres[2] > centres[0] + 5.0, "{centres:?}");
}

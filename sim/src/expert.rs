//! The expert driver that labels every frame (design: "Data"; the label comes
//! from the driver, never from the renderer).
//!
//! Pure pursuit on the lateral target path of [`World::lateral_target`]: the
//! centre of the lane the ego is in, moving to the other lane on the approach
//! to a stopped car in it and staying there (keep the lane unless blocked). The front
//! wheel angle δ maps to torque linearly: `torque = 0.5 − δ / (2·MAX_STEER)`,
//! so 0.5 is straight, < 0.5 left, > 0.5 right, clamped to [0, 1].

use crate::world::{EgoState, WHEELBASE, World};

/// Wheel angle (rad) at torque 0 (full left) and 1 (full right).
pub const MAX_STEER: f32 = 0.4;

/// Torque in [0, 1] for a front wheel angle (rad, left positive).
pub fn torque_from_steer(steer: f32) -> f32 {
    (0.5 - steer / (2.0 * MAX_STEER)).clamp(0.0, 1.0)
}

/// Front wheel angle (rad, left positive) for a torque (clamped to [0, 1]).
pub fn steer_from_torque(torque: f32) -> f32 {
    let t = if torque.is_finite() {
        torque.clamp(0.0, 1.0)
    } else {
        0.5
    };
    (0.5 - t) * 2.0 * MAX_STEER
}

/// Pure-pursuit expert.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Expert {
    /// Minimum look-ahead distance (m).
    pub min_lookahead: f32,
    /// Look-ahead time (s): look-ahead = max(min, speed · time).
    pub lookahead_time: f32,
}

impl Default for Expert {
    fn default() -> Self {
        Expert {
            min_lookahead: 5.0,
            lookahead_time: 0.7,
        }
    }
}

impl Expert {
    /// Front wheel angle (rad, left positive) the expert applies.
    pub fn steer(&self, world: &World, ego: &EgoState) -> f32 {
        let road = &world.road;
        let lookahead = self.min_lookahead.max(ego.speed * self.lookahead_time);
        let target_s = ego.s + lookahead;
        let (tx, ty) = road.point(target_s, world.lateral_target(target_s));
        let (ex, ey) = road.point(ego.s, ego.d);
        let yaw = road.pose_at(ego.s).heading + ego.heading_error;
        let (dx, dy) = (tx - ex, ty - ey);
        let fwd = dx * yaw.cos() + dy * yaw.sin();
        let left = -dx * yaw.sin() + dy * yaw.cos();
        let dist = (fwd * fwd + left * left).sqrt().max(1e-3);
        let alpha = left.atan2(fwd);
        (2.0 * WHEELBASE * alpha.sin() / dist)
            .atan()
            .clamp(-MAX_STEER, MAX_STEER)
    }

    /// The expert's torque label in [0, 1].
    pub fn torque(&self, world: &World, ego: &EgoState) -> f32 {
        torque_from_steer(self.steer(world, ego))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::environments;
    use crate::world::{Road, Task};

    fn curve_world(curvature: f32) -> World {
        let env = environments::by_name("suburb").expect("env");
        let mut w = World::generate(&env, 1, 100.0);
        w.road = Road::from_segments(&[(30.0, 0.0), (200.0, curvature)], 3.5, 2.0);
        w.obstacles.clear();
        w
    }

    #[test]
    fn left_curve_below_half_right_curve_above() {
        let left = curve_world(1.0 / 30.0);
        let right = curve_world(-1.0 / 30.0);
        let e = Expert::default();
        let tl = e.torque(&left, &left.start_state(60.0));
        let tr = e.torque(&right, &right.start_state(60.0));
        assert!(tl < 0.45, "left curve torque {tl}");
        assert!(tr > 0.55, "right curve torque {tr}");
        let straight = curve_world(0.0);
        let ts = e.torque(&straight, &straight.start_state(60.0));
        assert!((ts - 0.5).abs() < 0.01, "straight torque {ts}");
    }

    #[test]
    fn steers_into_the_other_lane_to_pass_an_obstacle_and_stays_there() {
        let env = environments::by_name("harbour").expect("env");
        let mut lanes = std::collections::HashSet::new();
        for seed in 0..8 {
            let w = World::scenario(&env, Task::Obstacle, seed);
            let o = w.obstacles[0];
            lanes.insert(o.lane);
            let torque = Expert::default().torque(&w, &w.start_state(o.s - 22.0));
            match o.lane {
                crate::world::Lane::Right => assert!(torque < 0.45, "seed {seed}: {torque}"),
                crate::world::Lane::Left => assert!(torque > 0.55, "seed {seed}: {torque}"),
            }
            // Past the car the path holds the other lane: no return manoeuvre.
            let beside = w.lateral_target(o.s);
            let past = w.lateral_target(o.s + 25.0);
            assert_eq!(beside, o.lane.other().centre(w.road.lane_width));
            assert_eq!(past, beside);
        }
        assert_eq!(lanes.len(), 2, "scenarios put the ego in both lanes");
    }

    #[test]
    fn torque_and_steer_are_inverse() {
        for t in [0.0, 0.2, 0.5, 0.8, 1.0] {
            assert!((torque_from_steer(steer_from_torque(t)) - t).abs() < 1e-6);
        }
        assert_eq!(steer_from_torque(f32::NAN), 0.0);
    }
}

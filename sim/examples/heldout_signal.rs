//! How much of a held-out set's rare-situation frames can tell a policy that
//! learnt the situation from one that did not, before any policy is trained.
//!
//! For the obstacle frames of each environment's balanced held-out set (as
//! `parl demo` and `island_gate` draw it), the share where the expert's
//! torque differs by more than the error threshold (0.1) from a *car-blind*
//! expert's: the same pure pursuit at the same pose, in the same world with
//! its stopped cars removed, keeping the lane the pose is in. A policy that
//! keeps its lane perfectly but never reacts to a stopped car errs on
//! exactly that share, so it bounds the offline gap a peer's data can show
//! on obstacles. Beside it, how precisely a policy that did learn the
//! situation must judge the distance to the car: the share of obstacle
//! frames where the expert's torque moves by more than the threshold when
//! the car stands 2, 3 or 4 m nearer or farther. For the turn frames, the
//! share where the expert steers more than the threshold away from straight
//! ahead.
//!
//! ```sh
//! cargo run --release -p parl-sim --example heldout_signal -- 0,1,2
//! ```

use parl_sim::environments;
use parl_sim::expert::Expert;
use parl_sim::frames::{balanced_eval_set, balanced_scenario_seed};
use parl_sim::world::{Task, World};

/// The held-out sets' error threshold (torque units).
const THRESHOLD: f32 = 0.1;
/// Frames per task type of the demo's held-out set, and the most that one
/// scenario gives (`balanced_eval_set`).
const PER_TASK: usize = 60;
const PER_SCENARIO: usize = 6;
/// Distance misjudgements (m) whose cost the table shows.
const MISJUDGED: [f32; 3] = [2.0, 3.0, 4.0];
/// The demo's salt for its held-out sets and how it draws robot seeds.
const HELDOUT_SALT: u64 = 0x00e7_a15e;

fn main() {
    let seeds: Vec<u64> = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "0,1,2".into())
        .split(',')
        .map(|s| s.trim().parse().expect("seeds: comma-separated integers"))
        .collect();
    let expert = Expert::default();
    println!(
        "| environment | seed | obstacle frames decided by the car | by position 1..6 | cost > 0.1 if the car is misjudged by 2 / 3 / 4 m | turn frames steering > 0.1 |"
    );
    println!("|---|---:|---:|---|---|---:|");
    for (i, name) in ["suburb", "downtown", "mountain"].iter().enumerate() {
        let env = environments::by_name(name).expect("built-in environment");
        for &master in &seeds {
            let seed = master.wrapping_mul(1000).wrapping_add(i as u64 + 1) ^ HELDOUT_SALT;
            let set = balanced_eval_set(&env, seed, PER_TASK, 64, 128);
            let mut by_position = [0usize; PER_SCENARIO];
            let mut decided = 0;
            let mut misjudged = [0usize; MISJUDGED.len()];
            let obstacle: Vec<_> = set.iter().filter(|f| f.task == Task::Obstacle).collect();
            for (k, frame) in obstacle.iter().enumerate() {
                let world = World::scenario(
                    &env,
                    Task::Obstacle,
                    balanced_scenario_seed(seed, (k / PER_SCENARIO) as u64),
                );
                let torque = expert.torque(&world, &frame.ego);
                let blind = world.car_blind(&frame.ego);
                if (torque - expert.torque(&blind, &frame.ego)).abs() > THRESHOLD {
                    decided += 1;
                    by_position[k % PER_SCENARIO] += 1;
                }
                for (count, &metres) in misjudged.iter_mut().zip(&MISJUDGED) {
                    let costly = [-metres, metres].iter().any(|&shift| {
                        let mut moved = world.clone();
                        moved.obstacles[0].s += shift;
                        (expert.torque(&moved, &frame.ego) - torque).abs() > THRESHOLD
                    });
                    *count += usize::from(costly);
                }
            }
            let turns = set
                .iter()
                .filter(|f| f.task == Task::Turn && (f.torque - 0.5).abs() > THRESHOLD)
                .count();
            let n_turn = set.iter().filter(|f| f.task == Task::Turn).count();
            let share = |n: usize| format!("{:.0} %", 100.0 * n as f32 / obstacle.len() as f32);
            println!(
                "| {name} | {master} | {} | {:?} | {} | {:.0} % |",
                share(decided),
                by_position,
                misjudged.map(share).join(" / "),
                100.0 * turns as f32 / n_turn as f32,
            );
        }
    }
}

//! Closed-loop failure rates of the expert and of a never-steering policy per
//! environment and task type: `cargo run -p parl-sim --example closed_loop -- [EPISODES]`.
use parl_sim::closed_loop::{ClosedLoopConfig, ConstantPolicy, ExpertPolicy, Policy, evaluate};
use parl_sim::world::Task;

fn main() -> anyhow::Result<()> {
    let episodes = std::env::args().nth(1).map_or(Ok(20), |s| s.parse())?;
    let cfg = ClosedLoopConfig {
        episodes_per_task: episodes,
        ..ClosedLoopConfig::default()
    };
    println!("| environment | policy | turn | obstacle | straight |");
    println!("|---|---|---|---|---|");
    for env in parl_sim::environments::all() {
        let policies: [(&str, Box<dyn Policy>); 2] = [
            ("expert", Box::new(ExpertPolicy::default())),
            ("constant 0.5", Box::new(ConstantPolicy(0.5))),
        ];
        for (name, mut policy) in policies {
            let r = evaluate(policy.as_mut(), &env, 1, &cfg);
            let pct = |t| 100.0 * r.failure_rate(t);
            println!(
                "| {} | {name} | {:.0} % | {:.0} % | {:.0} % |",
                env.name,
                pct(Task::Turn),
                pct(Task::Obstacle),
                pct(Task::Straight)
            );
        }
    }
    Ok(())
}

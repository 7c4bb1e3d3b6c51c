//! The robots' worlds: each robot records its own frames in its own
//! environment (its situation mix, so rare situations stay rare) and keeps a
//! balanced evaluation set of that environment as its held-out split. Both
//! are written in our dataset format, which the robot pipeline then loads
//! like any user's data.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use parl_sim::dataset::{Dataset, ours};
use parl_sim::environments;
use parl_sim::frames::{RecordingConfig, balanced_eval_set, record};

use super::settings::{DemoSettings, ROBOT_ENVIRONMENTS};

/// One robot's data on disk.
#[derive(Debug, Clone)]
pub struct RobotWorld {
    /// Robot name.
    pub name: String,
    /// Its environment.
    pub environment: String,
    /// Its world seed.
    pub seed: u64,
    /// `train/` + `heldout/` inside.
    pub data_dir: PathBuf,
}

/// Records robot `index`'s data in `env_name` under `root`.
pub fn generate(
    settings: &DemoSettings,
    index: usize,
    env_name: &str,
    root: &Path,
) -> Result<RobotWorld> {
    let env = environments::by_name(env_name).context("unknown environment")?;
    let seed = settings.robot_seed(index);
    let cfg = RecordingConfig {
        height: settings.height,
        width: settings.width,
        ..RecordingConfig::default()
    };
    let name = robot_name(index, env_name);
    let data_dir = root.join(&name);
    let train = Dataset::from_frames(record(&env, seed, settings.train_frames, cfg));
    ours::write(&data_dir.join("train"), &train)
        .with_context(|| format!("writing {env_name} training data"))?;
    let heldout = Dataset::from_frames(balanced_eval_set(
        &env,
        seed ^ 0x00e7_a15e,
        settings.heldout_per_task,
        settings.height,
        settings.width,
    ));
    ours::write(&data_dir.join("heldout"), &heldout)
        .with_context(|| format!("writing {env_name} held-out data"))?;
    Ok(RobotWorld {
        name,
        environment: env_name.to_owned(),
        seed,
        data_dir,
    })
}

/// `robot-ENV` for the first robot of an environment, `robot-ENV-K` for its
/// K-th (a fleet larger than the list of environments repeats them).
fn robot_name(index: usize, env_name: &str) -> String {
    match index / ROBOT_ENVIRONMENTS.len() {
        0 => format!("robot-{env_name}"),
        k => format!("robot-{env_name}-{}", k + 1),
    }
}

/// Records a fleet of `robots` robots under `root`: robot `i` drives in
/// `ROBOT_ENVIRONMENTS[i % 3]` with its own world seed, so a fleet of more
/// than three repeats environments in differently seeded worlds.
pub fn fleet(settings: &DemoSettings, robots: usize, root: &Path) -> Result<Vec<RobotWorld>> {
    (0..robots)
        .map(|i| {
            let env = ROBOT_ENVIRONMENTS[i % ROBOT_ENVIRONMENTS.len()];
            let world = generate(settings, i, env, root)?;
            tracing::info!(robot = %world.name, frames = settings.train_frames, seed = world.seed, "recorded");
            Ok(world)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeated_environments_get_distinct_names() {
        assert_eq!(robot_name(0, "suburb"), "robot-suburb");
        assert_eq!(robot_name(3, "suburb"), "robot-suburb-2");
        assert_eq!(robot_name(7, "downtown"), "robot-downtown-3");
    }
}

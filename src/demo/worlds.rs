//! The robots' worlds: each robot records its own frames in its own
//! environment (its situation mix, so rare situations stay rare) and keeps a
//! balanced evaluation set of that environment as its held-out split, and a
//! second one, drawn the same way from other scenarios, as its validation
//! set (a development set drawn like the test set and disjoint from it: it
//! chooses the epoch every policy keeps, the held-out set chooses nothing).
//! All are written in our dataset format, which the robot pipeline then
//! loads like any user's data.

use std::path::Path;

use anyhow::{Context, Result};
use parl_client::pipeline::dagger::{Learner, record_with_recovery};
use parl_client::pipeline::data::{DataError, DataSource, RobotData};
use parl_sim::dataset::{Dataset, ours};
use parl_sim::environments;
use parl_sim::frames::{RecordingConfig, balanced_eval_set};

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
    /// The directories its data is read from, at least one (world data:
    /// one in our format, `train/` + `heldout/` (+ `validation/`) inside).
    pub sources: Vec<DataSource>,
}

impl RobotWorld {
    /// Its data, from every source; frames of foreign layouts resized to
    /// `resolution` (height, width) when given.
    pub fn load_data(&self, resolution: Option<(u32, u32)>) -> Result<RobotData, DataError> {
        RobotData::load_sources(&self.sources, resolution)
    }
}

/// Mixed into a robot's world seed for its held-out scenarios.
const HELDOUT_SALT: u64 = 0x00e7_a15e;
/// Mixed into it for its validation scenarios: a different seed, so the
/// validation set shares no scenario (and so no frame) with the held-out set.
const VALIDATION_SALT: u64 = 0x7a1d_a7e5;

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
        steer_noise: settings.steer_noise,
        side_views: settings.side_views,
        late_views: settings.late_views,
        ..RecordingConfig::default()
    };
    let name = robot_name(index, env_name);
    let data_dir = root.join(&name);
    // The robot's DAgger learner is the round's own policy network.
    let policy = settings.policy()?;
    // The learners' training checkpoints, removed once the data is recorded.
    let scratch = root.join(format!(".dagger-{name}"));
    let dagger = parl_client::pipeline::dagger::DaggerConfig {
        training: parl_client::pipeline::training::TrainingConfig {
            batch_size: settings.batch_size,
            learning_rate: settings.learning_rate,
            ..settings.dagger.training.clone()
        },
        ..settings.dagger.clone()
    };
    let frames = record_with_recovery(
        &env,
        seed,
        settings.train_frames,
        cfg,
        &dagger,
        Learner {
            policy: &policy,
            scratch: &scratch,
        },
        &mut |iteration, frames| {
            tracing::info!(robot = %name, iteration, frames, "DAgger iteration recorded");
        },
    )
    .with_context(|| format!("recording {env_name}'s data"))?;
    if scratch.exists() {
        std::fs::remove_dir_all(&scratch)
            .with_context(|| format!("removing {}", scratch.display()))?;
    }
    let train = Dataset::from_frames(frames);
    ours::write(&data_dir.join("train"), &train)
        .with_context(|| format!("writing {env_name} training data"))?;
    write_balanced_set(
        &env,
        seed ^ HELDOUT_SALT,
        settings.heldout_per_task,
        settings,
        &data_dir,
        "heldout",
    )?;
    if settings.validation_per_task > 0 {
        write_balanced_set(
            &env,
            seed ^ VALIDATION_SALT,
            settings.validation_per_task,
            settings,
            &data_dir,
            "validation",
        )?;
    }
    Ok(RobotWorld {
        name,
        environment: env_name.to_owned(),
        seed,
        sources: vec![DataSource::ours(&data_dir)],
    })
}

/// Writes `data_dir/split`: a balanced evaluation set of `env`, `per_task`
/// frames of every task type, drawn from the scenarios of `seed`.
fn write_balanced_set(
    env: &environments::Environment,
    seed: u64,
    per_task: usize,
    settings: &DemoSettings,
    data_dir: &Path,
    split: &str,
) -> Result<()> {
    let set = balanced_eval_set(env, seed, per_task, settings.height, settings.width);
    ours::write(&data_dir.join(split), &Dataset::from_frames(set))
        .with_context(|| format!("writing {} {split} data", env.name))?;
    Ok(())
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

    /// Every frame's pixels of one split of `world`.
    fn pixels(world: &RobotWorld, split: &str) -> Result<Vec<Vec<u8>>> {
        Ok(ours::read(&world.sources[0].dir.join(split))?
            .iter()
            .map(|s| s.rgb.as_raw().clone())
            .collect())
    }

    #[test]
    fn validation_is_balanced_and_disjoint_from_heldout() -> Result<()> {
        let settings = DemoSettings {
            height: 16,
            width: 32,
            train_frames: 4,
            heldout_per_task: 6,
            validation_per_task: 6,
            ..DemoSettings::tiny(3)
        };
        let dir = tempfile::tempdir()?;
        let world = generate(&settings, 1, "downtown", dir.path())?;
        let validation = ours::read(&world.sources[0].dir.join("validation"))?;
        for task in parl_sim::world::Task::ALL {
            let n = validation.iter().filter(|s| s.task == Some(task)).count();
            assert_eq!(n, 6, "{task:?}: drawn like the held-out set, balanced");
        }
        let heldout: std::collections::HashSet<_> =
            pixels(&world, "heldout")?.into_iter().collect();
        let shared = pixels(&world, "validation")?
            .iter()
            .filter(|p| heldout.contains(*p))
            .count();
        assert_eq!(shared, 0, "no validation frame is a held-out frame");
        Ok(())
    }

    #[test]
    fn validation_scenarios_are_never_heldout_scenarios() {
        use parl_sim::frames::{MAX_BALANCED_SCENARIOS, balanced_scenario_seed};
        // Every robot of the demo's seeds and of larger fleets.
        for master in 0..4 {
            let settings = DemoSettings::full(master);
            for robot in 0..6 {
                let seed = settings.robot_seed(robot);
                let heldout: std::collections::HashSet<u64> = (0..MAX_BALANCED_SCENARIOS)
                    .map(|k| balanced_scenario_seed(seed ^ HELDOUT_SALT, k))
                    .collect();
                assert!(
                    (0..MAX_BALANCED_SCENARIOS)
                        .all(|k| !heldout
                            .contains(&balanced_scenario_seed(seed ^ VALIDATION_SALT, k))),
                    "master seed {master}, robot {robot}: a validation scenario is a held-out one"
                );
            }
        }
    }

    #[test]
    fn no_validation_set_when_its_size_is_zero() -> Result<()> {
        let settings = DemoSettings {
            height: 16,
            width: 32,
            train_frames: 4,
            heldout_per_task: 2,
            validation_per_task: 0,
            ..DemoSettings::tiny(3)
        };
        let dir = tempfile::tempdir()?;
        let world = generate(&settings, 1, "downtown", dir.path())?;
        assert!(!world.sources[0].dir.join("validation").exists());
        Ok(())
    }

    #[test]
    fn repeated_environments_get_distinct_names() {
        assert_eq!(robot_name(0, "suburb"), "robot-suburb");
        assert_eq!(robot_name(3, "suburb"), "robot-suburb-2");
        assert_eq!(robot_name(7, "downtown"), "robot-downtown-3");
    }
}

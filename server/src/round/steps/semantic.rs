//! Semantic augmentation (design step 4): Where/What trained on the maps the
//! robots uploaded, then `instances_per_map` new cars or pedestrians
//! inserted into each. Stores the AUGMENTED_MAP_SET (whose index names each
//! map's source robot, source map and inserted instances) and the trained
//! WHERE_WHAT module, in one transaction.

use std::collections::BTreeMap;

use candle_core::Device;
use parl_dat::checkpoint::{parameters_of, to_safetensors_bytes};
use parl_dat::train::where_what::WhereWhatTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_dat::where_what::{WhereWhatConfig, instance_tensors, real_instances};
use parl_proto::bundle::{BundleIndex, FrameSource, InsertedInstance};
use parl_proto::v1::ArtifactKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::inputs::{
    MapFrame, PickedFrames, RobotUploads, decode_map_members, encode_maps, pick_maps,
    pick_stored_maps, stored,
};
use super::{Cancel, CloudError, CloudResult, blocking, model_config, publish, seed};
use crate::domain::RoundConfig;
use crate::state::ServerState;
use crate::store::Store;

/// Optimiser steps Where/What gets (rounded up to whole epochs): enough for
/// its boxes to leave their initial position on a two-core budget; the
/// validity check keeps insertions sensible either way.
pub const WHERE_WHAT_STEPS: usize = 60;
/// Where/What mini-batch size.
const WHERE_WHAT_BATCH: usize = 32;

/// What the step produced (also what a restarted step finds stored).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AugmentedMaps {
    /// The AUGMENTED_MAP_SET.
    pub map_set: String,
    /// The WHERE_WHAT module.
    pub where_what: String,
}

/// The maps the cloud takes from one robot's MAP_BUNDLE (at most
/// `augment_maps_per_robot`, task-balanced when its bundle is tagged),
/// still PNG-encoded.
#[derive(Debug, Clone)]
pub struct RobotMaps {
    /// Client id.
    pub robot: i64,
    /// The picked frames and the bundle's index.
    pub picked: PickedFrames,
}

/// The frames the cloud takes from a robot's bundle: at most
/// `augment_maps_per_robot`, task-balanced.
fn robot_pick(config: &RoundConfig) -> impl FnOnce(&BundleIndex) -> Vec<usize> + use<> {
    let per_robot = config.augment_maps_per_robot as usize;
    move |index| task_balanced(index.frames.len(), &index.tasks, per_robot)
}

impl RobotMaps {
    /// The pick from a MAP_BUNDLE in memory.
    pub fn from_bundle(robot: i64, bundle: &[u8], config: &RoundConfig) -> CloudResult<Self> {
        let picked = pick_maps(
            bundle,
            config.image_height,
            config.image_width,
            &bundle_name(robot),
            robot_pick(config),
        )?;
        Ok(Self { robot, picked })
    }

    /// The pick from a stored MAP_BUNDLE, read a chunk at a time.
    pub async fn from_store(
        store: &Store,
        robot: i64,
        sha256: &str,
        config: &RoundConfig,
    ) -> CloudResult<Self> {
        let picked = pick_stored_maps(
            store,
            sha256,
            config.image_height,
            config.image_width,
            &bundle_name(robot),
            robot_pick(config),
        )
        .await?;
        Ok(Self { robot, picked })
    }
}

fn bundle_name(robot: i64) -> String {
    format!("robot {robot}'s MAP_BUNDLE")
}

/// The round's augmented maps: found in the store, or computed and stored.
pub async fn ensure_augmented_maps(
    state: &ServerState,
    round_id: i64,
    config: &RoundConfig,
    uploads: &[RobotUploads],
    cancel: &Cancel,
) -> CloudResult<AugmentedMaps> {
    let store = &state.store;
    let sets = stored(store, round_id, ArtifactKind::AugmentedMapSet).await?;
    let modules = stored(store, round_id, ArtifactKind::WhereWhat).await?;
    if let (Some(map_set), Some(where_what)) = (sets, modules) {
        return Ok(AugmentedMaps {
            map_set,
            where_what,
        });
    }
    let mut robots = Vec::with_capacity(uploads.len());
    for upload in uploads {
        robots.push(RobotMaps::from_store(store, upload.robot, &upload.map_bundle, config).await?);
    }
    let (config, cancel) = (config.clone(), cancel.clone());
    let started = std::time::Instant::now();
    let (set, module) = blocking(state, "semantic_augmentation", move || {
        augment(&config, round_id, &robots, &cancel)
    })
    .await?;
    let shas = publish(
        state,
        round_id,
        vec![
            (ArtifactKind::WhereWhat, module),
            (ArtifactKind::AugmentedMapSet, set),
        ],
    )
    .await?;
    let [where_what, map_set] = <[String; 2]>::try_from(shas)
        .map_err(|_| CloudError::Task("semantic augmentation stored the wrong artifacts".into()))?;
    tracing::info!(round = round_id, seconds = started.elapsed().as_secs_f32(), %map_set, "semantic augmentation stored");
    Ok(AugmentedMaps {
        map_set,
        where_what,
    })
}

/// At most `k` of `n` indices, evenly spaced from 0.
pub fn evenly_spaced(n: usize, k: usize) -> Vec<usize> {
    let k = k.min(n);
    (0..k).map(|i| i * n / k).collect()
}

/// At most `k` of `n` maps, spread evenly over the task types of `tasks`
/// (one tag per map, or none): each type gets an equal share, a type with
/// fewer maps gives its spare share to the others, and within a type the
/// picks are evenly spaced; in bundle order. Without tags, [`evenly_spaced`].
///
/// Why: taken evenly, a situation rare in a robot's bundle stays rare among
/// its augmented maps, and a peer's rare situation (downtown's stopped car)
/// is exactly what the others must learn from it (docs/round.md,
/// "Departures").
pub fn task_balanced(n: usize, tasks: &[String], k: usize) -> Vec<usize> {
    if tasks.len() != n || tasks.is_empty() {
        return evenly_spaced(n, k);
    }
    let mut groups: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, t) in tasks.iter().enumerate() {
        groups.entry(t.as_str()).or_default().push(i);
    }
    // Water-filling: smallest groups first, each taking at most an even
    // share of what is left.
    let mut by_size: Vec<&Vec<usize>> = groups.values().collect();
    by_size.sort_by_key(|g| g.len());
    let (mut left, mut picked) = (k.min(n), Vec::with_capacity(k.min(n)));
    for (done, group) in by_size.iter().enumerate() {
        let share = left / (by_size.len() - done);
        let take = share.min(group.len());
        picked.extend(
            evenly_spaced(group.len(), take)
                .into_iter()
                .map(|j| group[j]),
        );
        left -= take;
    }
    picked.sort_unstable();
    picked
}

/// The pooled maps of every robot (at most `per_robot` each, task-balanced
/// when its bundle is tagged) with their provenance.
pub fn pool_maps(robots: &[RobotMaps]) -> CloudResult<Vec<(MapFrame, FrameSource)>> {
    let mut pooled = Vec::new();
    for robot in robots {
        let index = &robot.picked.index;
        for (i, map) in decode_map_members(&robot.picked, &bundle_name(robot.robot))? {
            let source = FrameSource {
                robot: robot.robot as u64,
                map: i as u32,
                frame: map.name.clone(),
                inserted: Vec::new(),
                task: index.tasks.get(i).cloned(),
            };
            pooled.push((map, source));
        }
    }
    if pooled.is_empty() {
        return Err(CloudError::Input(
            "the robots' MAP_BUNDLEs hold no map".into(),
        ));
    }
    Ok(pooled)
}

/// Trains Where/What on the real car and pedestrian instances of `maps`
/// (an untrained, seeded module when there are none), in whole epochs.
pub fn train_where_what(
    cfg: &WhereWhatConfig,
    maps: &[MapFrame],
    height: usize,
    width: usize,
    round_id: i64,
    cancel: &Cancel,
) -> CloudResult<WhereWhatTrainer> {
    let dev = Device::Cpu;
    let mut trainer = WhereWhatTrainer::new(cfg, seed(round_id, "where/what"), &dev)?;
    let mut items = Vec::new();
    for map in maps {
        items.extend(real_instances(
            cfg,
            &map.semantic,
            &map.instances,
            height,
            width,
            &dev,
        )?);
    }
    if items.is_empty() {
        tracing::warn!(
            round = round_id,
            "no car or pedestrian in the pooled maps: Where/What inserts untrained"
        );
        return Ok(trainer);
    }
    let data = TensorSource::new(instance_tensors(cfg, &items, &dev)?)?;
    let epochs = WHERE_WHAT_STEPS.div_ceil(items.len().div_ceil(WHERE_WHAT_BATCH));
    let shuffle = seed(round_id, "where/what shuffle");
    for epoch in 0..epochs {
        cancel.check()?;
        // One epoch per call, each shuffled by its own seed: the same
        // sequence of batches as one call over all epochs.
        run_epochs(
            &mut trainer,
            &data,
            &LoopConfig {
                epochs: 1,
                batch_size: WHERE_WHAT_BATCH,
                seed: shuffle.wrapping_add(epoch as u64),
                progress: false,
            },
            None,
        )?;
    }
    tracing::info!(
        round = round_id,
        instances = items.len(),
        epochs,
        "Where/What trained"
    );
    Ok(trainer)
}

/// The whole step: pool, train, insert; returns the encoded map set and
/// the module's safetensors.
pub fn augment(
    config: &RoundConfig,
    round_id: i64,
    robots: &[RobotMaps],
    cancel: &Cancel,
) -> CloudResult<(Vec<u8>, Vec<u8>)> {
    let model = model_config(config)?;
    let (h, w) = (config.image_height as usize, config.image_width as usize);
    let pooled = pool_maps(robots)?;
    let maps: Vec<MapFrame> = pooled.iter().map(|(m, _)| m.clone()).collect();
    let trainer = train_where_what(&model.where_what, &maps, h, w, round_id, cancel)?;
    let module = trainer.model();
    let classes: Vec<u8> = model.where_what.classes.iter().map(|c| c.class).collect();
    if classes.is_empty() {
        return Err(CloudError::Task(
            "Where/What has no insertable class".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed(round_id, "insertion"));
    let mut out_maps = Vec::with_capacity(pooled.len());
    let mut sources = Vec::with_capacity(pooled.len());
    for (map, mut source) in pooled {
        cancel.check()?;
        let (mut semantic, mut instances) = (map.semantic, map.instances);
        for _ in 0..config.instances_per_map {
            let class = classes[rng.random_range(0..classes.len())];
            let out = module.insert(&semantic, &instances, h, w, class, 1, &mut rng)?;
            source
                .inserted
                .extend(out.inserted.iter().map(|i| InsertedInstance {
                    id: i.id,
                    class: i.class,
                    pixels: i.pixels as u32,
                }));
            (semantic, instances) = (out.semantic, out.instances);
        }
        out_maps.push(MapFrame {
            name: format!("r{}/{}", source.robot, source.frame),
            semantic,
            instances,
        });
        sources.push(source);
    }
    let inserted: usize = sources.iter().map(|s| s.inserted.len()).sum();
    tracing::info!(
        round = round_id,
        maps = out_maps.len(),
        inserted,
        "instances inserted"
    );
    let set = encode_maps(&out_maps, sources, config.image_height, config.image_width)?;
    let module_bytes = to_safetensors_bytes(&parameters_of(trainer.generator_vars())?)?;
    Ok((set, module_bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evenly_spaced_takes_at_most_k_spread_over_n() {
        assert_eq!(evenly_spaced(10, 4), vec![0, 2, 5, 7]);
        assert_eq!(evenly_spaced(3, 64), vec![0, 1, 2]);
        assert!(evenly_spaced(0, 5).is_empty());
    }

    #[test]
    fn task_balanced_gives_each_type_an_even_share_and_spare_shares_to_the_others() {
        let tags = |spec: &[(&str, usize)]| -> Vec<String> {
            spec.iter()
                .flat_map(|&(t, n)| std::iter::repeat_n(t.to_owned(), n))
                .collect()
        };
        let count = |tasks: &[String], picked: &[usize], t: &str| {
            picked.iter().filter(|&&i| tasks[i] == t).count()
        };
        // Downtown: 192 obstacle, 808 straight frames, 200 maps: 100 each.
        let downtown = tags(&[("straight", 404), ("obstacle", 192), ("straight", 404)]);
        let picked = task_balanced(1000, &downtown, 200);
        assert_eq!(picked.len(), 200);
        assert_eq!(count(&downtown, &picked, "obstacle"), 100);
        assert!(
            picked.windows(2).all(|w| w[0] < w[1]),
            "bundle order, no repeats"
        );
        // A type with fewer maps than its share gives the rest away.
        let rare = tags(&[("turn", 10), ("straight", 500), ("obstacle", 90)]);
        let picked = task_balanced(600, &rare, 150);
        assert_eq!(
            [
                count(&rare, &picked, "turn"),
                count(&rare, &picked, "obstacle"),
                count(&rare, &picked, "straight")
            ],
            [10, 70, 70]
        );
        // More wanted than there are: all of them; untagged: evenly spaced.
        assert_eq!(task_balanced(3, &tags(&[("turn", 3)]), 64), vec![0, 1, 2]);
        assert_eq!(task_balanced(10, &[], 4), evenly_spaced(10, 4));
    }
}

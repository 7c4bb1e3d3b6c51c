//! Where/What: shapes, gradients, reconstruction, reloading and insertion on the synthetic street.

use std::collections::HashMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::insertion::next_instance_id;
use super::*;
use crate::checkpoint::load_varmap;
use crate::testing::assert_every_parameter_gets_a_gradient;
use crate::testing::street_layout::{CAR, H, PERSON, ROAD, SIDEWALK, W, synthetic_street_map};
use crate::train::where_what::{WHERE_WHAT_FILE, WhereWhatTrainer};
use crate::train::{LoopConfig, TensorSource, run_epochs};

fn cfg() -> WhereWhatConfig {
    WhereWhatConfig::tiny()
}

fn training_set(n: u64) -> anyhow::Result<Vec<Tensor>> {
    let mut items = Vec::new();
    for s in 0..n {
        let (sem, inst) = synthetic_street_map(s);
        items.extend(real_instances(&cfg(), &sem, &inst, H, W, &Device::Cpu)?);
    }
    Ok(instance_tensors(&cfg(), &items, &Device::Cpu)?)
}

#[test]
fn resampling_and_new_ids() {
    let src: Vec<u8> = (0..16).collect(); // 4x4
    assert_eq!(resample_nearest(&src, 4, 4, 2, 2), vec![5, 7, 13, 15]);
    assert_eq!(resample_nearest(&src, 4, 4, 4, 4), src);
    assert_eq!(next_instance_id(&[0, 26000, 26004, 24001], 26), 26005);
    assert_eq!(next_instance_id(&[0, 7], 24), 24000);
}

#[test]
fn real_instances_have_exact_boxes_masks_and_are_erased() -> anyhow::Result<()> {
    let mut sem = vec![ROAD; H * W];
    let mut inst = vec![0u32; H * W];
    for y in 20..24 {
        for x in 10..18 {
            sem[y * W + x] = CAR;
            inst[y * W + x] = 13000;
        }
    }
    let items = real_instances(&cfg(), &sem, &inst, H, W, &Device::Cpu)?;
    assert_eq!(items.len(), 1);
    assert_eq!(items[0].boxes, [0.125, 0.125, -0.5625, 0.375]);
    assert!(items[0].mask.iter().all(|&v| v == 1.));
    assert_eq!(items[0].class_index, 1);
    // The erased scene has no car pixel and no instance edge.
    let car_channel = items[0]
        .scene
        .get(CAR as usize)?
        .sum_all()?
        .to_scalar::<f32>()?;
    let edges = items[0].scene.get(20)?.sum_all()?.to_scalar::<f32>()?;
    assert_eq!((car_channel, edges), (0., 0.));
    Ok(())
}

#[test]
fn shapes_and_gradients_reach_every_parameter() -> anyhow::Result<()> {
    let t = WhereWhatTrainer::new(&cfg(), 0, &Device::Cpu)?;
    let batch = training_set(2)?;
    let b = batch[0].dim(0)?;
    assert_eq!(batch[0].dims(), &[b, 21, 16, 32]);
    let z = gaussian(&mut ChaCha8Rng::seed_from_u64(0), b, 4, &Device::Cpu)?;
    let (boxes, masks) = t.model().propose(&batch[0], &batch[3], &z, &z)?;
    assert_eq!(boxes.dims(), &[b, 4]);
    assert_eq!(masks.dims(), &[b, 1, 8, 8]);
    let l = t.losses(&batch)?;
    assert_eq!(l.parts.len(), 13);
    assert_every_parameter_gets_a_gradient(
        t.generator_vars(),
        &l.generator,
        "where/what generators",
    );
    assert_every_parameter_gets_a_gradient(
        t.discriminator_vars(),
        &l.discriminator,
        "where/what discriminators",
    );
    let (g, d) = WhereWhat::tensor_specs(&cfg())?;
    assert_eq!(
        g.len(),
        crate::checkpoint::specs_of(t.generator_vars()).len()
    );
    assert!(d.contains_key("affine.fc0.weight") && g.contains_key("what.mask_bias"));
    Ok(())
}

#[test]
fn reconstruction_falls_on_a_tiny_set_and_reloads_identically() -> anyhow::Result<()> {
    let mut t = WhereWhatTrainer::new(&cfg(), 1, &Device::Cpu)?;
    let batch = training_set(4)?;
    let data = TensorSource::new(batch.clone())?;
    let dir = tempfile::tempdir()?;
    let lc = LoopConfig {
        epochs: 30,
        batch_size: 64,
        seed: 0,
        progress: false,
    };
    let hist = run_epochs(&mut t, &data, &lc, Some(dir.path()))?;
    let first = &hist[0];
    let last = &hist[29];
    for name in ["recon_box", "recon_mask", "penalty"] {
        let (a, b) = (first.values[name], last.values[name]);
        eprintln!("{name}: {a} -> {b}");
        assert!(b < 0.8 * a || b < 1e-3, "{name}: {a} -> {b}");
    }
    let fresh = WhereWhatTrainer::new(&cfg(), 42, &Device::Cpu)?;
    load_varmap(fresh.generator_vars(), &dir.path().join(WHERE_WHAT_FILE))?;
    let z = gaussian(
        &mut ChaCha8Rng::seed_from_u64(3),
        batch[0].dim(0)?,
        4,
        &Device::Cpu,
    )?;
    let (b1, m1) = t.model().propose(&batch[0], &batch[3], &z, &z)?;
    let (b2, m2) = fresh.model().propose(&batch[0], &batch[3], &z, &z)?;
    assert_eq!(b1.to_vec2::<f32>()?, b2.to_vec2::<f32>()?);
    assert_eq!(
        m1.flatten_all()?.to_vec1::<f32>()?,
        m2.flatten_all()?.to_vec1::<f32>()?
    );
    Ok(())
}

#[test]
fn insertion_changes_the_map_only_inside_new_valid_instances() -> anyhow::Result<()> {
    let t = WhereWhatTrainer::new(&cfg(), 2, &Device::Cpu)?;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut inserted = 0;
    for seed in 0..4 {
        let (sem, inst) = synthetic_street_map(100 + seed);
        for (class, support) in [(CAR, vec![ROAD]), (PERSON, vec![ROAD, SIDEWALK])] {
            let out = t.model().insert(&sem, &inst, H, W, class, 2, &mut rng)?;
            assert!(out.inserted.len() <= 2);
            let new_ids: Vec<u32> = out.inserted.iter().map(|i| i.id).collect();
            for p in 0..H * W {
                let changed = out.semantic[p] != sem[p] || out.instances[p] != inst[p];
                if changed {
                    assert!(
                        new_ids.contains(&out.instances[p]),
                        "pixel {p} changed outside a new instance"
                    );
                    assert_eq!(out.semantic[p], class);
                    // Never on top of an existing instance.
                    assert!(inst[p] < 1000, "pixel {p} overwrote instance {}", inst[p]);
                }
            }
            for i in &out.inserted {
                assert!(!inst.contains(&i.id), "id {} reused", i.id);
                let count = out.instances.iter().filter(|&&id| id == i.id).count();
                assert_eq!(count, i.pixels);
                // Rule 4: the bottom edge stands on a supporting class of the original map.
                let mut bottom: HashMap<usize, usize> = HashMap::new();
                for p in (0..H * W).filter(|&p| out.instances[p] == i.id) {
                    let e = bottom.entry(p % W).or_insert(p);
                    *e = (*e).max(p);
                }
                let on = bottom
                    .values()
                    .filter(|&&p| support.contains(&sem[p]))
                    .count();
                assert!(on * 2 >= bottom.len());
            }
            inserted += out.inserted.len();
        }
    }
    assert!(inserted > 0, "nothing was inserted");
    let (sem, inst) = synthetic_street_map(0);
    assert!(t.model().insert(&sem, &inst, H, W, 5, 1, &mut rng).is_err());
    assert!(matches!(
        t.model().insert(&sem[1..], &inst, H, W, CAR, 1, &mut rng),
        Err(crate::Error::MapSize { .. })
    ));
    Ok(())
}

//! Trains Where/What on synthetic street layouts (a road trapezoid with sidewalks, buildings,
//! sky, a few cars on the road and a pedestrian on a sidewalk) and measures how plausible its
//! insertions are, with the support rule of the validity check off (learned placement only)
//! and on: the fraction of inserted cars whose bottom edge stands on road, of pedestrians on
//! road or sidewalk, and of insertions overlapping an existing instance.
//!
//! `cargo run -p parl-dat --example where_what_plausibility -- [epochs] [train maps]`
//! (the world crate's maps replace these layouts once it lands).

use std::collections::HashMap;

use anyhow::Result;
use candle_core::Device;
use parl_dat::testing::street_layout::{CAR, H, PERSON, ROAD, SIDEWALK, W, synthetic_street_map};
use parl_dat::train::where_what::WhereWhatTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_dat::where_what::{WhereWhatConfig, instance_tensors, real_instances};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn bottom_on(sem: &[u8], inst: &[u32], id: u32, ok: &[u8]) -> bool {
    let mut bottom: HashMap<usize, usize> = HashMap::new();
    for p in (0..H * W).filter(|&p| inst[p] == id) {
        let e = bottom.entry(p % W).or_insert(p);
        *e = (*e).max(p);
    }
    let on = bottom.values().filter(|&&p| ok.contains(&sem[p])).count();
    on * 2 >= bottom.len()
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let epochs: usize = args.get(1).map(|a| a.parse()).transpose()?.unwrap_or(30);
    let n_maps: u64 = args.get(2).map(|a| a.parse()).transpose()?.unwrap_or(100);
    let dev = Device::Cpu;
    let mut cfg = WhereWhatConfig::tiny();
    cfg.max_tries = 64;
    let mut items = Vec::new();
    for s in 0..n_maps {
        let (sem, inst) = synthetic_street_map(s);
        items.extend(real_instances(&cfg, &sem, &inst, H, W, &dev)?);
    }
    println!(
        "training on {} instances from {n_maps} maps, {epochs} epochs",
        items.len()
    );
    let data = TensorSource::new(instance_tensors(&cfg, &items, &dev)?)?;
    let mut trainer = WhereWhatTrainer::new(&cfg, 0, &dev)?;
    let lc = LoopConfig {
        epochs,
        batch_size: 32,
        seed: 0,
        progress: true,
    };
    let t0 = std::time::Instant::now();
    let hist = run_epochs(&mut trainer, &data, &lc, None)?;
    println!("trained in {:.1} s", t0.elapsed().as_secs_f32());
    for e in [0, hist.len() / 2, hist.len() - 1] {
        let v = &hist[e].values;
        println!(
            "epoch {e:3}: recon_box {:.4} recon_mask {:.4} penalty {:.4} d_affine {:.3} d_layout_box {:.3}",
            v["recon_box"], v["recon_mask"], v["penalty"], v["d_affine"], v["d_layout_box"]
        );
    }
    for require_support in [false, true] {
        let mut model_cfg = cfg.clone();
        model_cfg.require_support = require_support;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (mut cars, mut cars_on_road, mut people, mut people_ok, mut overlaps) = (0, 0, 0, 0, 0);
        let mut rejected = parl_dat::where_what::Rejections::default();
        for s in 0..100u64 {
            let (sem, inst) = synthetic_street_map(1_000_000 + s);
            let model = trainer.model().with_config(&model_cfg);
            for class in [CAR, PERSON] {
                let out = model.insert(&sem, &inst, H, W, class, 1, &mut rng)?;
                let r = out.rejected;
                rejected.empty += r.empty;
                rejected.outside_image += r.outside_image;
                rejected.overlap += r.overlap;
                rejected.no_support += r.no_support;
                for i in &out.inserted {
                    let covered_existing =
                        (0..H * W).any(|p| out.instances[p] == i.id && inst[p] >= 1000);
                    overlaps += covered_existing as usize;
                    if class == CAR {
                        cars += 1;
                        cars_on_road += bottom_on(&sem, &out.instances, i.id, &[ROAD]) as usize;
                    } else {
                        people += 1;
                        people_ok +=
                            bottom_on(&sem, &out.instances, i.id, &[ROAD, SIDEWALK]) as usize;
                    }
                }
            }
        }
        println!(
            "support rule {}: cars {cars}/100 inserted, {:.1}% on road; pedestrians {people}/100, {:.1}% on road/sidewalk; overlaps {overlaps}; rejected {rejected:?}",
            if require_support { "on " } else { "off" },
            100. * cars_on_road as f32 / cars.max(1) as f32,
            100. * people_ok as f32 / people.max(1) as f32,
        );
    }
    Ok(())
}

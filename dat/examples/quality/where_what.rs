//! Where/What insertion plausibility on the world's maps: trained on the semantic and instance
//! maps of world frames, it inserts cars and pedestrians into held-out maps; measured with the
//! validity check's support rule off (learned placement only) and on (as PARL inserts).

use std::collections::HashMap;
use std::time::Instant;

use anyhow::Result;
use candle_core::Device;
use clap::Args;
use parl_dat::train::where_what::WhereWhatTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_dat::where_what::{Rejections, WhereWhatConfig, instance_tensors, real_instances};
use parl_sim::classes::{CAR, LANE_MARKING, PERSON, ROAD, SIDEWALK};
use parl_sim::frames::Frame;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::report::{Report, Table, f, grid, palette_image, pct, save_png};
use crate::world::{self, H, W};

#[derive(Debug, Args)]
pub struct WhereWhatArgs {
    /// Environments whose maps it trains on and is measured on.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "suburb,downtown,mountain,harbour"
    )]
    pub envs: Vec<String>,
    /// Training maps per environment.
    #[arg(long, default_value_t = 150)]
    pub frames: usize,
    /// Held-out maps per environment.
    #[arg(long, default_value_t = 50)]
    pub eval_maps: usize,
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Instances of each class inserted per map (one at a time, each sees the ones before).
    #[arg(long, default_value_t = 1)]
    pub k: usize,
    /// Candidates the networks propose per inserted instance.
    #[arg(long, default_value_t = 64)]
    pub max_tries: usize,
    /// `tiny`, `two_core` or `paper` Where/What geometry.
    #[arg(long, default_value = "two_core")]
    pub preset: String,
}

/// Whether most of the instance's bottom edge (the lowest pixel of each of its columns) lies
/// on one of `ok` in the map before insertion: the ground it stands on.
fn stands_on(sem_before: &[u8], inst_after: &[u32], id: u32, ok: &[u8]) -> bool {
    let mut bottom: HashMap<usize, usize> = HashMap::new();
    for p in (0..H * W).filter(|&p| inst_after[p] == id) {
        let e = bottom.entry(p % W).or_insert(p);
        *e = (*e).max(p);
    }
    let on = bottom
        .values()
        .filter(|&&p| ok.contains(&sem_before[p]))
        .count();
    on * 2 >= bottom.len()
}

#[derive(Debug, Default, Clone)]
struct Tally {
    attempts: usize,
    inserted: usize,
    supported: usize,
    overlaps: usize,
    changed_outside: usize,
    pixels: usize,
    rejected: Rejections,
}

impl Tally {
    fn add_rejections(&mut self, r: &Rejections) {
        self.rejected.empty += r.empty;
        self.rejected.outside_image += r.outside_image;
        self.rejected.overlap += r.overlap;
        self.rejected.no_support += r.no_support;
    }
}

pub fn run(args: &WhereWhatArgs, seed: u64, report: &mut Report) -> Result<()> {
    let dev = Device::Cpu;
    let t0 = Instant::now();
    let mut cfg: WhereWhatConfig = parl_dat::Config::preset(&args.preset)?.where_what;
    cfg.max_tries = args.max_tries;
    let mut items = Vec::new();
    let mut counts = HashMap::new();
    let mut evals: Vec<(String, Vec<Frame>)> = Vec::new();
    for (i, name) in args.envs.iter().enumerate() {
        let env = world::env(name)?;
        for fr in world::train_frames(&env, seed + i as u64, args.frames) {
            let found = real_instances(
                &cfg,
                &world::semantic(&fr),
                &world::instances(&fr),
                H,
                W,
                &dev,
            )?;
            for it in &found {
                *counts
                    .entry((name.clone(), it.class_index))
                    .or_insert(0usize) += 1;
            }
            items.extend(found);
        }
        evals.push((
            name.clone(),
            world::heldout_frames(&env, seed + i as u64, args.eval_maps),
        ));
    }
    let class_name = |ci: usize| {
        if cfg.classes[ci].class == CAR {
            "cars"
        } else {
            "pedestrians"
        }
    };
    let per_env: Vec<String> = args
        .envs
        .iter()
        .map(|e| {
            let c = |ci| counts.get(&(e.clone(), ci)).copied().unwrap_or(0);
            format!(
                "{e}: {} {}, {} {}",
                c(0),
                class_name(0),
                c(1),
                class_name(1)
            )
        })
        .collect();
    report.note(&format!(
        "Where/What `{}` preset (layout {}×{}, mask {}), trained on the world maps of {:?} at \
         {H}×{W}: {} training maps per environment → {} real instances ({}); {} epochs, batch {}; \
         measured on {} held-out maps per environment (other worlds), {} insertion(s) per class \
         per map, {} candidates per insertion; data prepared in {:.0} s",
        args.preset,
        cfg.layout_height,
        cfg.layout_width,
        cfg.mask_size,
        args.envs,
        args.frames,
        items.len(),
        per_env.join("; "),
        args.epochs,
        args.batch,
        args.eval_maps,
        args.k,
        cfg.max_tries,
        t0.elapsed().as_secs_f32()
    ));
    let data = TensorSource::new(instance_tensors(&cfg, &items, &dev)?)?;
    let mut trainer = WhereWhatTrainer::new(&cfg, seed, &dev)?;
    let lc = LoopConfig {
        epochs: args.epochs,
        batch_size: args.batch,
        seed,
        progress: true,
    };
    let t_train = Instant::now();
    let hist = run_epochs(&mut trainer, &data, &lc, None)?;
    let secs = t_train.elapsed().as_secs_f32();
    let keys = [
        "recon_box",
        "recon_mask",
        "kl_where",
        "kl_what",
        "penalty",
        "g_adv_box",
        "d_layout_box",
        "d_affine",
        "d_shape",
    ];
    let mut header = vec!["epoch"];
    header.extend(keys);
    let mut table = Table::new("Where/What training losses", &header);
    let last = hist.len().saturating_sub(1);
    let mut shown: Vec<usize> = vec![0, last / 4, last / 2, 3 * last / 4, last];
    shown.dedup();
    for e in shown {
        let mut row = vec![(e + 1).to_string()];
        row.extend(
            keys.iter()
                .map(|k| f(hist[e].get(k).unwrap_or(f32::NAN), 4)),
        );
        table.row(row);
    }
    report.table(&table);
    report.note(&format!("training took {secs:.0} s\n"));

    let mut summary = Table::new(
        "Insertions into held-out world maps",
        &[
            "support rule",
            "environment",
            "class",
            "inserted / tried",
            "on support",
            "overlap with existing",
            "map changed outside the new instance",
            "mean px",
            "rejected candidates (empty / outside / overlap / no support)",
        ],
    );
    let mut pictures = Vec::new();
    for require_support in [false, true] {
        let mut model_cfg = cfg.clone();
        model_cfg.require_support = require_support;
        let model = trainer.model().with_config(&model_cfg);
        let mut totals: HashMap<u8, Tally> = HashMap::new();
        for (env_name, maps) in &evals {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a5e);
            let mut tallies: HashMap<u8, Tally> = HashMap::new();
            for (m, fr) in maps.iter().enumerate() {
                let (sem, inst) = (world::semantic(fr), world::instances(fr));
                let mut after_all = (sem.clone(), inst.clone());
                for class in [CAR, PERSON] {
                    let out = model.insert(&sem, &inst, H, W, class, args.k, &mut rng)?;
                    let t = tallies.entry(class).or_default();
                    t.attempts += args.k;
                    t.add_rejections(&out.rejected);
                    let new: Vec<bool> = (0..H * W)
                        .map(|p| out.inserted.iter().any(|i| out.instances[p] == i.id))
                        .collect();
                    t.changed_outside += (0..H * W).any(|p| {
                        !new[p] && (out.semantic[p] != sem[p] || out.instances[p] != inst[p])
                    }) as usize;
                    for i in &out.inserted {
                        t.inserted += 1;
                        t.pixels += i.pixels;
                        t.overlaps += (0..H * W)
                            .any(|p| out.instances[p] == i.id && inst[p] >= 1000)
                            as usize;
                        let ok: &[u8] = if class == CAR {
                            &[ROAD, LANE_MARKING]
                        } else {
                            &[ROAD, LANE_MARKING, SIDEWALK]
                        };
                        t.supported += stands_on(&sem, &out.instances, i.id, ok) as usize;
                        for p in (0..H * W).filter(|&p| out.instances[p] == i.id) {
                            after_all.0[p] = class;
                        }
                    }
                }
                if require_support && m < 2 {
                    pictures.push(vec![
                        fr.rgb.clone(),
                        palette_image(&sem, H, W),
                        palette_image(&after_all.0, H, W),
                    ]);
                }
            }
            for class in [CAR, PERSON] {
                let t = tallies.remove(&class).unwrap_or_default();
                summary.row(row(require_support, env_name, class, &t));
                let tot = totals.entry(class).or_default();
                tot.attempts += t.attempts;
                tot.inserted += t.inserted;
                tot.supported += t.supported;
                tot.overlaps += t.overlaps;
                tot.changed_outside += t.changed_outside;
                tot.pixels += t.pixels;
                tot.add_rejections(&t.rejected);
            }
        }
        for class in [CAR, PERSON] {
            let t = totals.remove(&class).unwrap_or_default();
            summary.row(row(require_support, "**all**", class, &t));
        }
    }
    report.table(&summary);
    report.note("on support: cars with most of their bottom edge on road (lane markings count as road); pedestrians on road or sidewalk (targets ≥ 90 % and ≥ 80 %). Overlap: a new instance covering any pixel of an existing thing instance (must be 0).\n");
    let path = report.out().join("where_what.png");
    save_png(&grid(&pictures), &path)?;
    report.note(&format!(
        "image: `{}` (rows: two held-out maps per environment in the order {:?}; columns: frame | semantic map | after inserting {} car(s) and {} pedestrian(s), support rule on)",
        path.display(), args.envs, args.k, args.k
    ));
    Ok(())
}

fn row(require_support: bool, env: &str, class: u8, t: &Tally) -> Vec<String> {
    let r = &t.rejected;
    vec![
        if require_support { "on" } else { "off" }.into(),
        env.to_string(),
        if class == CAR { "car" } else { "pedestrian" }.into(),
        format!("{} / {}", t.inserted, t.attempts),
        pct(t.supported, t.inserted),
        t.overlaps.to_string(),
        t.changed_outside.to_string(),
        if t.inserted > 0 {
            format!("{:.1}", t.pixels as f32 / t.inserted as f32)
        } else {
            "–".into()
        },
        format!(
            "{} / {} / {} / {}",
            r.empty, r.outside_image, r.overlap, r.no_support
        ),
    ]
}

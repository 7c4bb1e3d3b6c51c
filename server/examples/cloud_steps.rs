//! Times each cloud step of a round on this machine, outside the server:
//! FedAvg, semantic augmentation (Where/What training + insertion),
//! painting and scoring in every style, label aggregation and the assisted
//! policy, for `robots` robots × `maps` maps each at `height`×`width` with
//! seeded (untrained) robot networks.
//!
//! `cargo run --release -p parl-server --example cloud_steps -- [robots] [maps] [height] [width] [preset]`
//! (defaults: 3 64 64 128 tiny).

use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use candle_nn::VarMap;
use parl_dat::checkpoint::{parameters_of, to_safetensors_bytes};
use parl_dat::discriminator::MultiscaleDiscriminator;
use parl_dat::generator::{Encoder, StyleHead};
use parl_dat::init::seeded_var_builder;
use parl_dat::testing::street_layout::synthetic_street_map;
use parl_server::domain::LabelWeighting;
use parl_server::round::RoundConfig;
use parl_server::round::aggregate::{Answer, MapToLabel, aggregate, label_set};
use parl_server::round::experience::Experience;
use parl_server::round::steps::paint::{StyleInputs, package, paint_style};
use parl_server::round::steps::semantic::{RobotMaps, augment};
use parl_server::round::steps::{Cancel, policy};

/// Street maps (32×64) scaled up by whole factors to `h`×`w`, as a MAP_BUNDLE.
fn bundle(robot: u64, maps: usize, h: usize, w: usize) -> Result<Vec<u8>> {
    use parl_dat::testing::street_layout::{H, W};
    use parl_proto::bundle::{BundleIndex, BundleWriter, Layer, VERSION};
    let (fy, fx) = (h / H, w / W);
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Semantic, Layer::Instance],
        height: h as u32,
        width: w as u32,
        frames: (0..maps).map(|i| format!("frame{i:04}")).collect(),
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index)?;
    for m in 0..maps {
        let (sem, inst) = synthetic_street_map(robot * 10_000 + m as u64);
        let at = |y: usize, x: usize| (y / fy) * W + x / fx;
        let sem: Vec<u8> = (0..h * w).map(|p| sem[at(p / w, p % w)]).collect();
        let inst: Vec<u16> = (0..h * w).map(|p| inst[at(p / w, p % w)] as u16).collect();
        let png = |img: image::DynamicImage| -> Result<Vec<u8>> {
            let mut out = std::io::Cursor::new(Vec::new());
            img.write_to(&mut out, image::ImageFormat::Png)?;
            Ok(out.into_inner())
        };
        let sem = image::GrayImage::from_raw(w as u32, h as u32, sem).context("semantic")?;
        let inst = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, inst)
            .context("instance")?;
        writer.push_frame(&[
            &png(image::DynamicImage::ImageLuma8(sem))?,
            &png(image::DynamicImage::ImageLuma16(inst))?,
        ])?;
    }
    Ok(writer.finish()?)
}

fn seeded<T>(
    seed: u64,
    build: impl FnOnce(candle_nn::VarBuilder<'static>) -> candle_core::Result<T>,
) -> Result<Vec<u8>> {
    let vars = VarMap::new();
    build(seeded_var_builder(&vars, seed, &Device::Cpu))?;
    Ok(to_safetensors_bytes(&parameters_of(&vars)?)?)
}

fn main() -> Result<()> {
    parl_server::init_tracing(parl_server::LogFormat::Text);
    let args: Vec<String> = std::env::args().collect();
    let arg = |i: usize, default: usize| -> Result<usize> {
        Ok(args
            .get(i)
            .map(|a| a.parse())
            .transpose()?
            .unwrap_or(default))
    };
    let (robots, maps, h, w) = (arg(1, 3)?, arg(2, 64)?, arg(3, 64)?, arg(4, 128)?);
    let preset = args.get(5).cloned().unwrap_or_else(|| "tiny".into());
    let config = RoundConfig {
        model_preset: preset.clone(),
        image_height: h as u32,
        image_width: w as u32,
        augment_maps_per_robot: maps as u32,
        ..RoundConfig::default()
    };
    let model = parl_dat::Config::preset(&preset)?.at_resolution(h, w);
    let cancel = Cancel::new();
    println!("{robots} robots x {maps} maps at {h}x{w}, preset {preset}");

    let t = Instant::now();
    let updates = (0..robots as u64)
        .map(|r| {
            let bytes = seeded(r, |vb| Encoder::new(&model.generator, vb))?;
            let specs = Encoder::tensor_specs(&model.generator)?;
            Ok((
                parl_dat::checkpoint::validate_safetensors(&specs, &bytes)?,
                10 + r,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let encoder = to_safetensors_bytes(&parl_dat::fedavg::fedavg(&updates)?)?;
    println!(
        "fedavg (decode + average + encode): {:.2} s",
        t.elapsed().as_secs_f32()
    );

    let robot_maps = (0..robots as u64)
        .map(|r| {
            Ok(RobotMaps::from_bundle(
                r as i64 + 1,
                &bundle(r, maps, h, w)?,
                &config,
            )?)
        })
        .collect::<Result<Vec<_>>>()?;
    let t = Instant::now();
    let (set, _module) = augment(&config, 1, &robot_maps, &cancel)?;
    println!(
        "semantic augmentation (Where/What {} steps + insertion): {:.2} s",
        parl_server::round::steps::semantic::WHERE_WHAT_STEPS,
        t.elapsed().as_secs_f32()
    );

    let t = Instant::now();
    let (_, augmented) =
        parl_server::round::steps::inputs::decode_maps(&set, h as u32, w as u32, "map set")?;
    let styles = (0..robots as u64)
        .map(|r| {
            Ok(StyleInputs {
                robot: r as i64 + 1,
                head: (
                    "h".into(),
                    seeded(100 + r, |vb| StyleHead::new(&model.generator, vb))?,
                ),
                discriminator: (
                    "d".into(),
                    seeded(200 + r, |vb| {
                        MultiscaleDiscriminator::new(&model.discriminator, vb)
                    })?,
                ),
                filter: None,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let painted = styles
        .iter()
        .map(|s| paint_style(&config, &augmented, &encoder, s, &cancel))
        .collect::<Result<Vec<_>, _>>()?;
    let mut config = config;
    // Untrained discriminators score near 0: let every image through so the
    // policy trains on the whole set, as with trained ones.
    config.filter_threshold = 0.0;
    let (artifacts, scores) = package(&config, 1, "set", "enc", &augmented, &styles, &painted)?;
    println!(
        "painting + scoring {} images + encoding {} image sets: {:.2} s",
        robots * augmented.len(),
        artifacts.len() - 1,
        t.elapsed().as_secs_f32()
    );

    let t = Instant::now();
    let answers: Vec<Answer> = (0..augmented.len())
        .flat_map(|m| {
            (0..robots as i64).map(move |r| Answer {
                map: m,
                robot: r + 1,
                work_item: 1,
                style_robot: r + 1,
                frame_index: 0,
                torque: 0.5 + 0.01 * r as f32,
            })
        })
        .collect();
    let maps: Vec<MapToLabel> = augmented
        .iter()
        .map(|m| MapToLabel {
            frame: m.name.clone(),
            ..MapToLabel::default()
        })
        .collect();
    let labels = label_set(
        1,
        "set",
        0.1,
        2,
        LabelWeighting::Equal,
        aggregate(&maps, &answers, 0.1, 2, &Experience::equal()),
    );
    println!("aggregation: {:.3} s", t.elapsed().as_secs_f32());

    let t = Instant::now();
    let sets: Vec<Vec<u8>> = artifacts[..artifacts.len() - 1]
        .iter()
        .map(|(_, b)| b.clone())
        .collect();
    policy::train(&config, 1, &scores, &labels, &sets, &cancel)?;
    println!(
        "assisted policy ({} images x {} epochs): {:.2} s",
        robots * augmented.len(),
        config.assisted_policy_epochs,
        t.elapsed().as_secs_f32()
    );
    Ok(())
}

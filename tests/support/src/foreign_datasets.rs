//! Small datasets in the Cityscapes layout and as AirSim recordings,
//! written from our samples, for tests of the loaders' consumers (the
//! robot pipeline reads them as a user's data).

use std::fmt::Write as _;
use std::path::Path;

use image::{ImageBuffer, Luma};
use parl_sim::classes::{self, CLASSES, INSTANCE_DIVISOR};
use parl_sim::dataset::Sample;
use parl_sim::frames::{RecordingConfig, record};

/// `frames` frames the built-in world's expert records in `environment`
/// (world seed `seed`) at `height` × `width`, as samples with maps,
/// steering and task types: what the writers below turn into foreign data.
pub fn recorded_samples(
    environment: &str,
    seed: u64,
    frames: usize,
    height: u32,
    width: u32,
) -> Vec<Sample> {
    let env = parl_sim::environments::by_name(environment).expect("a built-in environment");
    let cfg = RecordingConfig {
        height,
        width,
        ..RecordingConfig::default()
    };
    record(&env, seed, frames, cfg)
        .into_iter()
        .map(Sample::from)
        .collect()
}

/// Cityscapes' label id of the `road` class, which our lane marking (no
/// Cityscapes label) is written as.
const ROAD_LABEL: u8 = 7;

fn label_id(train_id: u8) -> u8 {
    CLASSES
        .iter()
        .find(|c| c.id == train_id)
        .and_then(|c| c.cityscapes_label_id)
        .unwrap_or(ROAD_LABEL)
}

/// Writes `samples` (with maps) as split `split` of city `city` under
/// `root`: `leftImg8bit/`, and `gtFine/` label and instance ids. Steering
/// is not written: Cityscapes has none.
pub fn write_cityscapes(root: &Path, split: &str, city: &str, samples: &[Sample]) {
    let images = root.join("leftImg8bit").join(split).join(city);
    let truth = root.join("gtFine").join(split).join(city);
    std::fs::create_dir_all(&images).expect("mkdir leftImg8bit");
    std::fs::create_dir_all(&truth).expect("mkdir gtFine");
    for (i, s) in samples.iter().enumerate() {
        let prefix = format!("{city}_000000_{i:06}");
        let semantic = s.semantic.as_ref().expect("a sample with maps");
        let instance = s.instance.as_ref().expect("a sample with maps");
        s.rgb
            .save(images.join(format!("{prefix}_leftImg8bit.png")))
            .expect("save frame");
        let labels =
            ImageBuffer::<Luma<u8>, _>::from_fn(semantic.width(), semantic.height(), |x, y| {
                Luma([label_id(semantic.get_pixel(x, y).0[0])])
            });
        labels
            .save(truth.join(format!("{prefix}_gtFine_labelIds.png")))
            .expect("save labels");
        // Things: label * 1000 + k; stuff: the plain label id.
        let ids =
            ImageBuffer::<Luma<u16>, _>::from_fn(instance.width(), instance.height(), |x, y| {
                let ours = instance.get_pixel(x, y).0[0];
                Luma([match classes::instance_class(ours) {
                    Some(class) => {
                        u16::from(label_id(class)) * INSTANCE_DIVISOR + ours % INSTANCE_DIVISOR
                    }
                    None => u16::from(labels.get_pixel(x, y).0[0]),
                }])
            });
        ids.save(truth.join(format!("{prefix}_gtFine_instanceIds.png")))
            .expect("save instance ids");
    }
}

/// Writes `samples` (with steering) as one AirSim recording in `run`:
/// `airsim_rec.txt` (steering `2 · torque − 1`) and `images/`. Maps are not
/// written: AirSim recordings have none.
pub fn write_airsim(run: &Path, samples: &[Sample]) {
    let images = run.join("images");
    std::fs::create_dir_all(&images).expect("mkdir images");
    let mut record =
        String::from("Timestamp\tSpeed (kmph)\tThrottle\tSteering\tBrake\tGear\tImageName\n");
    for (i, s) in samples.iter().enumerate() {
        let name = format!("img_{i:06}.png");
        s.rgb.save(images.join(&name)).expect("save frame");
        let steering = 2.0 * s.torque.expect("a steered sample") - 1.0;
        writeln!(record, "{}\t20\t0.5\t{steering}\t0\tN\t{name}", 1000 + i).expect("write");
    }
    std::fs::write(run.join("airsim_rec.txt"), record).expect("write airsim_rec.txt");
}

/// Frames with maps a user annotated beside their drives.
const ANNOTATED_FRAMES: usize = 12;

/// A user's data as AirSim drives plus a few annotated frames, at 16 × 32:
/// `steered` frames the expert records in `environment` (world seed
/// `seed`) as one AirSim recording in `run`, and 12 more of the same world
/// (seed + 50) with maps in the Cityscapes layout under `annotated`, split
/// `train`, city `environment`.
pub fn write_drives_and_annotations(
    run: &Path,
    annotated: &Path,
    environment: &str,
    seed: u64,
    steered: usize,
) {
    let frames = |seed, n| recorded_samples(environment, seed, n, 16, 32);
    write_airsim(run, &frames(seed, steered));
    write_cityscapes(
        annotated,
        "train",
        environment,
        &frames(seed + 50, ANNOTATED_FRAMES),
    );
}

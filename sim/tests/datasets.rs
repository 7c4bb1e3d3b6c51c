//! Dataset formats on tiny fixtures that the tests write themselves.

use std::fs;
use std::path::Path;

use image::{ImageBuffer, Luma, Rgb, RgbImage};
use parl_sim::classes;
use parl_sim::dataset::airsim::{self, AirSimOptions};
use parl_sim::dataset::cityscapes::{self, CityscapesOptions};
use parl_sim::dataset::{Dataset, DatasetError, Sample, ours};
use parl_sim::environments;
use parl_sim::frames::{RecordingConfig, record};
use parl_sim::render::{InstanceMap, SemanticMap};
use parl_sim::world::Task;

fn small_dataset() -> Dataset {
    let env = environments::by_name("suburb").expect("env");
    let cfg = RecordingConfig {
        height: 16,
        width: 32,
        ..RecordingConfig::default()
    };
    let mut ds = Dataset::from_frames(record(&env, 4, 5, cfg));
    // A robot may have frames without maps or labels.
    ds.samples.push(Sample {
        name: "bare".into(),
        rgb: RgbImage::from_pixel(32, 16, Rgb([10, 20, 30])),
        semantic: None,
        instance: None,
        torque: None,
        task: None,
        environment: "suburb".into(),
    });
    ds
}

fn written(dir: &Path) -> Dataset {
    let ds = small_dataset();
    let manifest = ours::write(dir, &ds).expect("write");
    assert_eq!(
        (
            manifest.frames,
            manifest.with_semantic,
            manifest.with_instance
        ),
        (6, 5, 5)
    );
    assert_eq!(manifest.version, ours::VERSION);
    ds
}

#[test]
fn our_format_round_trips() {
    let dir = tempfile::tempdir().expect("tempdir");
    let ds = written(dir.path());
    let back = ours::read(dir.path()).expect("read");
    assert_eq!(back.len(), ds.len());
    for (a, b) in ds.iter().zip(back.iter()) {
        assert_eq!(a.rgb, b.rgb);
        assert_eq!(a.semantic, b.semantic);
        assert_eq!(a.instance, b.instance);
        assert_eq!(a.torque, b.torque);
        assert_eq!(a.task, b.task);
        assert_eq!(a.environment, b.environment);
    }
    assert_eq!(back.labelled().count(), 5);
    assert_eq!(back.with_maps().count(), 5);
    // The instance PNG on disk is 16-bit.
    let inst = image::open(dir.path().join("instance/000000.png")).expect("png");
    assert_eq!(inst.color(), image::ColorType::L16);
}

fn error_of(dir: &Path) -> DatasetError {
    ours::read(dir).expect_err("bad input must fail")
}

#[test]
fn missing_frame_names_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    written(dir.path());
    fs::remove_file(dir.path().join("frames/000002.png")).expect("rm");
    let e = error_of(dir.path());
    assert!(matches!(e, DatasetError::Missing { .. }), "{e}");
    assert!(e.to_string().contains("frames/000002.png"), "{e}");
}

#[test]
fn wrong_size_unknown_class_and_bad_instance_are_typed_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    written(dir.path());
    let sem = dir.path().join("semantic/000001.png");
    SemanticMap::new(8, 8).save(&sem).expect("save");
    let e = error_of(dir.path());
    assert!(matches!(e, DatasetError::Size { found_w: 8, .. }), "{e}");
    assert!(e.to_string().contains("semantic/000001.png"));

    let mut bad = SemanticMap::new(32, 16);
    bad.put_pixel(3, 4, Luma([77]));
    bad.save(&sem).expect("save");
    let e = error_of(dir.path());
    assert!(
        matches!(
            e,
            DatasetError::UnknownClass {
                x: 3,
                y: 4,
                id: 77,
                ..
            }
        ),
        "{e}"
    );

    SemanticMap::new(32, 16).save(&sem).expect("save");
    let inst = dir.path().join("instance/000001.png");
    let mut wrong = InstanceMap::new(32, 16);
    wrong.put_pixel(0, 0, Luma([classes::instance_id(classes::CAR, 1)]));
    wrong.save(&inst).expect("save");
    let e = error_of(dir.path());
    assert!(matches!(e, DatasetError::InvalidInstance { .. }), "{e}");
}

#[test]
fn unreadable_png_names_the_file() {
    let dir = tempfile::tempdir().expect("tempdir");
    written(dir.path());
    fs::write(dir.path().join("frames/000003.png"), b"\x89PNG garbage").expect("write");
    let e = error_of(dir.path());
    assert!(matches!(e, DatasetError::Image { .. }), "{e}");
    assert!(e.to_string().contains("frames/000003.png"), "{e}");
}

#[test]
fn malformed_label_rows_name_the_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    written(dir.path());
    let labels = dir.path().join("labels.csv");
    let text = fs::read_to_string(&labels).expect("read");
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let original = lines[3].clone();
    for (bad, needle) in [
        ("000002.png,left,turn,suburb", "not a number"),
        ("000002.png,1.5,turn,suburb", "outside [0, 1]"),
        ("000002.png,0.5,uturn,suburb", "unknown task"),
        ("000002.png,0.5", "fields"),
    ] {
        lines[3] = bad.to_string();
        fs::write(&labels, lines.join("\n") + "\n").expect("write");
        let e = error_of(dir.path());
        match &e {
            DatasetError::Row { line, message, .. } => {
                assert_eq!(*line, 4, "{e}");
                assert!(message.contains(needle), "{e}");
            }
            other => panic!("expected a row error, got {other}"),
        }
        assert!(e.to_string().contains("labels.csv:4"), "{e}");
    }
    lines[3] = original;
    fs::write(&labels, lines.join("\n") + "\n").expect("write");
    assert!(ours::read(dir.path()).is_ok());
}

#[test]
fn manifest_version_and_count_are_checked() {
    let dir = tempfile::tempdir().expect("tempdir");
    written(dir.path());
    let path = dir.path().join("manifest.json");
    let text = fs::read_to_string(&path).expect("read");
    fs::write(&path, text.replace("\"version\": 1", "\"version\": 9")).expect("write");
    let e = error_of(dir.path());
    assert!(
        matches!(e, DatasetError::Manifest { .. }) && e.to_string().contains("version 9"),
        "{e}"
    );
    fs::write(&path, text.replace("\"frames\": 6", "\"frames\": 7")).expect("write");
    assert!(matches!(
        error_of(dir.path()),
        DatasetError::Manifest { .. }
    ));
    fs::remove_file(&path).expect("rm");
    assert!(matches!(error_of(dir.path()), DatasetError::Missing { .. }));
}

/// A 4×6 Cityscapes fixture: road (7), car instance 26001, person 24000,
/// sky (23), ego vehicle (1 → ignore).
fn cityscapes_fixture(root: &Path, label_override: Option<u8>) {
    let img_dir = root.join("leftImg8bit/val/aachen");
    let gt_dir = root.join("gtFine/val/aachen");
    fs::create_dir_all(&img_dir).expect("mkdir");
    fs::create_dir_all(&gt_dir).expect("mkdir");
    let labels: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_fn(6, 4, |x, y| {
        Luma([match (x, y) {
            (0, 0) => label_override.unwrap_or(23),
            (_, 0) => 23,
            (0..=1, _) => 26,
            (2, _) => 24,
            (5, 3) => 1,
            _ => 7,
        }])
    });
    let instances: InstanceMap = ImageBuffer::from_fn(6, 4, |x, y| {
        Luma([match (x, y) {
            (_, 0) => 23,
            (0..=1, _) => 26001,
            (2, _) => 24000,
            (5, 3) => 1,
            _ => 7,
        }])
    });
    let prefix = "aachen_000000_000019";
    RgbImage::from_pixel(6, 4, Rgb([1, 2, 3]))
        .save(img_dir.join(format!("{prefix}_leftImg8bit.png")))
        .expect("save");
    labels
        .save(gt_dir.join(format!("{prefix}_gtFine_labelIds.png")))
        .expect("save");
    instances
        .save(gt_dir.join(format!("{prefix}_gtFine_instanceIds.png")))
        .expect("save");
}

#[test]
fn cityscapes_labels_become_train_ids_and_instances_ours() {
    let dir = tempfile::tempdir().expect("tempdir");
    cityscapes_fixture(dir.path(), None);
    let ds = cityscapes::load(dir.path(), "val", &CityscapesOptions::default()).expect("load");
    assert_eq!(ds.len(), 1);
    let s = &ds.samples[0];
    assert_eq!(
        (s.name.as_str(), s.environment.as_str()),
        ("aachen_000000_000019", "aachen")
    );
    assert_eq!(s.torque, None);
    let sem = s.semantic.as_ref().expect("semantic");
    let inst = s.instance.as_ref().expect("instance");
    let at = |x, y| (sem.get_pixel(x, y).0[0], inst.get_pixel(x, y).0[0]);
    assert_eq!(at(1, 0), (classes::SKY, 0));
    assert_eq!(at(0, 2), (classes::CAR, 13001));
    assert_eq!(at(2, 1), (classes::PERSON, 11000));
    assert_eq!(at(4, 2), (classes::ROAD, 0));
    assert_eq!(at(5, 3), (classes::IGNORE, 0));

    let resized = cityscapes::load(
        dir.path(),
        "val",
        &CityscapesOptions {
            resize: Some((2, 3)),
            limit: None,
        },
    )
    .expect("load");
    assert_eq!(resized.resolution(), Some((2, 3)));
    assert!(cityscapes::load(dir.path(), "train", &CityscapesOptions::default()).is_err());
    let zero = CityscapesOptions {
        resize: Some((0, 3)),
        limit: None,
    };
    assert!(matches!(
        cityscapes::load(dir.path(), "val", &zero),
        Err(DatasetError::Layout { .. })
    ));
}

#[test]
fn cityscapes_bad_inputs_are_typed_errors() {
    let dir = tempfile::tempdir().expect("tempdir");
    cityscapes_fixture(dir.path(), Some(40));
    let e =
        cityscapes::load(dir.path(), "val", &CityscapesOptions::default()).expect_err("label 40");
    assert!(
        matches!(
            e,
            DatasetError::UnknownClass {
                id: 40,
                x: 0,
                y: 0,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("_gtFine_labelIds.png"), "{e}");

    let dir = tempfile::tempdir().expect("tempdir");
    cityscapes_fixture(dir.path(), None);
    let inst = dir
        .path()
        .join("gtFine/val/aachen/aachen_000000_000019_gtFine_instanceIds.png");
    fs::remove_file(&inst).expect("rm");
    let e =
        cityscapes::load(dir.path(), "val", &CityscapesOptions::default()).expect_err("missing");
    assert!(
        matches!(e, DatasetError::Missing { .. }) && e.to_string().contains("instanceIds"),
        "{e}"
    );

    InstanceMap::new(3, 3).save(&inst).expect("save");
    let e = cityscapes::load(dir.path(), "val", &CityscapesOptions::default()).expect_err("size");
    assert!(matches!(e, DatasetError::Size { .. }), "{e}");
}

fn airsim_fixture(run: &Path, rows: &[&str]) {
    fs::create_dir_all(run.join("images")).expect("mkdir");
    for i in 0..3 {
        RgbImage::from_pixel(8, 4, Rgb([i * 50, 0, 0]))
            .save(run.join(format!("images/img_{i}.png")))
            .expect("save");
    }
    let mut text =
        String::from("Timestamp\tSpeed (kmph)\tThrottle\tSteering\tBrake\tGear\tImageName\n");
    for r in rows {
        text.push_str(r);
        text.push('\n');
    }
    fs::write(run.join("airsim_rec.txt"), text).expect("write");
}

#[test]
fn airsim_steering_maps_to_torque() {
    let dir = tempfile::tempdir().expect("tempdir");
    airsim_fixture(
        &dir.path().join("normal_1"),
        &[
            "93683464\t0\t0.5\t0\t0\tN\timg_0.png",
            "93683564\t4.2\t0.5\t-0.5\t0\tForward\timg_1.png",
            "93683664\t8.1\t0.5\t1\t0\tForward\timg_2.png",
        ],
    );
    let ds = airsim::load(dir.path(), &AirSimOptions::default()).expect("load");
    let torques: Vec<Option<f32>> = ds.iter().map(|s| s.torque).collect();
    assert_eq!(torques, vec![Some(0.5), Some(0.25), Some(1.0)]);
    assert_eq!(ds.samples[2].rgb.get_pixel(0, 0).0, [100, 0, 0]);
    assert!(
        ds.iter()
            .all(|s| s.environment == "normal_1" && s.semantic.is_none() && s.task.is_none())
    );
    // The run folder itself can be given too.
    assert_eq!(
        airsim::load(&dir.path().join("normal_1"), &AirSimOptions::default())
            .expect("load")
            .len(),
        3
    );
}

#[test]
fn airsim_bad_rows_name_the_line() {
    for (rows, needle) in [
        (
            vec![
                "1\t0\t0\t0\t0\tN\timg_0.png",
                "2\t0\t0\tleft\t0\tN\timg_1.png",
            ],
            "not a number",
        ),
        (
            vec![
                "1\t0\t0\t0\t0\tN\timg_0.png",
                "2\t0\t0\t1.7\t0\tN\timg_1.png",
            ],
            "outside [-1, 1]",
        ),
        (
            vec!["1\t0\t0\t0\t0\tN\timg_0.png", "2\t0\t0\t0.1"],
            "fields",
        ),
    ] {
        let dir = tempfile::tempdir().expect("tempdir");
        airsim_fixture(dir.path(), &rows);
        let e = airsim::load(dir.path(), &AirSimOptions::default()).expect_err("bad row");
        assert!(matches!(e, DatasetError::Row { line: 3, .. }), "{e}");
        assert!(
            e.to_string().contains("airsim_rec.txt:3") && e.to_string().contains(needle),
            "{e}"
        );
    }
    let dir = tempfile::tempdir().expect("tempdir");
    airsim_fixture(dir.path(), &["1\t0\t0\t0\t0\tN\timg_9.png"]);
    let e = airsim::load(dir.path(), &AirSimOptions::default()).expect_err("missing image");
    assert!(
        matches!(e, DatasetError::Missing { .. }) && e.to_string().contains("img_9.png"),
        "{e}"
    );
    let empty = tempfile::tempdir().expect("tempdir");
    assert!(matches!(
        airsim::load(empty.path(), &AirSimOptions::default()),
        Err(DatasetError::Missing { .. })
    ));
}

#[test]
fn task_counts_and_resolution() {
    let ds = small_dataset();
    assert_eq!(ds.resolution(), Some((16, 32)));
    let total: usize = ds.task_counts().values().sum();
    assert_eq!(total, 5);
    assert!(ds.task_counts().keys().all(|t| Task::ALL.contains(t)));
}

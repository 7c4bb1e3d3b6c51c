//! The study on a real round: `parl demo --tiny` (in process) runs one to
//! CLOSED, a server is started again on the SQLite file it left, and the
//! study reads the round through that server's Admin service.

use std::path::Path;

use super::*;
use crate::demo::settings::{DemoSettings, ROBOT_ENVIRONMENTS};
use crate::demo::{DemoArgs, server};

/// A server on `db` (a finished demo's), on 127.0.0.1:0; stopped by the
/// returned sender.
async fn serve(
    db: &Path,
) -> Result<(
    String,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), parl_server::ServeError>>,
)> {
    let config = parl_server::Config {
        db: db.to_owned(),
        enrollment_key: server::ENROLLMENT_KEY.into(),
        admin_token: server::ADMIN_TOKEN.into(),
        ..parl_server::Config::default()
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let url = format!("http://{}", listener.local_addr()?);
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(parl_server::serve_on(listener, config, async {
        let _ = stopped.await;
    }));
    Ok((url, stop, task))
}

/// The demo's robots as it wrote them under `out`.
fn demo_worlds(settings: &DemoSettings, out: &Path) -> Vec<RobotWorld> {
    ROBOT_ENVIRONMENTS
        .iter()
        .enumerate()
        .map(|(i, env)| RobotWorld {
            name: format!("robot-{env}"),
            environment: (*env).to_owned(),
            seed: settings.robot_seed(i),
            sources: vec![parl_client::pipeline::data::DataSource::ours(
                out.join("robots").join(format!("robot-{env}")),
            )],
        })
        .collect()
}

/// Runs a demo of `args`' size, then the study (quick or not) on its round.
async fn demo_then_study(args: DemoArgs, quick: bool) -> Result<AugmentationStudy> {
    let settings = if args.tiny {
        DemoSettings::tiny(args.seed)
    } else {
        DemoSettings::quick(args.seed)
    };
    let out = args.out.clone();
    let seed = args.seed;
    crate::demo::run(args).await?;
    let (url, stop, task) = serve(&out.join("parl.db")).await?;
    let operator = Connection::connect(&url, Some(server::ADMIN_TOKEN)).await?;
    let rounds = operator.operator_rounds().await?;
    let round_id = rounds.first().context("the demo ran no round")?.id;
    let worlds = demo_worlds(&settings, &out);
    let study = run(&AugmentationInputs {
        operator: &operator,
        round_id,
        robots: &worlds,
        seed,
        quick,
        work_dir: &out.join("augmentation-work"),
    })
    .await;
    let _ = stop.send(());
    task.await??;
    study
}

fn in_unit(v: f32, what: &str) {
    assert!((0.0..=1.0).contains(&v), "{what} = {v} is not in [0, 1]");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tiny_round_gives_a_row_per_method() -> Result<()> {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("demo");
    let study = demo_then_study(
        DemoArgs {
            quick: false,
            tiny: true,
            out: out.clone(),
            seed: 5,
            labeller_epochs: None,
            assisted_epochs: None,
            model_preset: None,
            label_weighting: parl_server::domain::LabelWeighting::Experience,
        },
        true,
    )
    .await?;

    let chance = 1. / study.robots.len() as f32;
    assert!(
        study.classifier.heldout_accuracy > chance,
        "the style classifier is at chance on real frames: {:?}",
        study.classifier
    );
    assert_eq!(study.targets.len(), 1, "quick studies one target robot");
    let t = &study.targets[0];
    assert!(
        t.inputs > 0 && t.inputs < t.train_frames,
        "{} inputs",
        t.inputs
    );
    let methods: Vec<Method> = t.rows.iter().map(|r| r.method).collect();
    assert_eq!(methods, Method::ALL.to_vec());
    for r in &t.rows {
        let name = r.method.name();
        for v in [r.pass_rate, r.mean_score, r.fidelity]
            .into_iter()
            .flatten()
        {
            in_unit(v, name);
        }
        let d = &r.downstream;
        in_unit(d.error_rate.mean, name);
        for (task, rate) in &d.task_error_rate {
            in_unit(rate.mean, &format!("{name} {task}"));
        }
        assert!(
            d.mae.mean.is_finite() && d.mae.mean >= 0.,
            "{name} MAE {:?}",
            d.mae
        );
        assert_eq!(d.train_samples, t.inputs + r.trained_samples, "{name}");
        assert!(r.trained_samples <= r.samples, "{name}");
    }
    let row = |m: Method| t.rows.iter().find(|r| r.method == m).expect("row");
    assert_eq!(row(Method::NoAugmentation).samples, 0);
    assert_eq!(row(Method::ColourJitter).samples, 2 * t.inputs);
    // Two other robots paint each input's map.
    assert_eq!(row(Method::DatStyle).samples, 2 * t.inputs);
    assert_eq!(row(Method::DatSemantic).samples, t.inputs_augmented);
    assert!(
        t.inputs_augmented > 0,
        "the round augmented none of the inputs' maps"
    );
    assert!(
        row(Method::DatSemantic).inserted > 0,
        "Where/What inserted nothing"
    );
    assert_eq!(
        row(Method::DatBoth).inserted,
        row(Method::DatSemantic).inserted,
        "an augmented map painted in three styles holds its insertions once"
    );
    assert_eq!(
        row(Method::DatBoth).samples,
        3 * t.inputs_augmented + 2 * t.inputs
    );

    let md = markdown(&study);
    for m in Method::ALL {
        assert!(
            md.contains(&format!("| {} |", m.name())),
            "no row for {}",
            m.name()
        );
    }
    let charts_dir = dir.path().join("charts");
    let written = charts(&study, &charts_dir)?;
    assert_eq!(written.len(), 4);
    for p in &written {
        let img = image::open(p)?;
        assert!(
            img.width() > 32 && img.height() > 16,
            "{} is empty",
            p.display()
        );
    }
    Ok(())
}

/// `PARL_AUGMENTATION_OUT=DIR cargo test --release -p parl quick_round_study
/// -- --ignored --nocapture`: the quick demo's round, then the quick study;
/// report and charts in DIR (the numbers the docs quote).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "minutes: the quick demo and study, for the report"]
async fn quick_round_study() -> Result<()> {
    let out = std::env::var_os("PARL_AUGMENTATION_OUT")
        .map(PathBuf::from)
        .context("set PARL_AUGMENTATION_OUT to the report directory")?;
    let study = demo_then_study(
        DemoArgs {
            quick: true,
            tiny: false,
            out: out.join("demo"),
            seed: 0,
            labeller_epochs: None,
            assisted_epochs: None,
            model_preset: None,
            label_weighting: parl_server::domain::LabelWeighting::Experience,
        },
        true,
    )
    .await?;
    let md = markdown(&study);
    std::fs::write(out.join("augmentation.md"), &md)?;
    charts(&study, &out)?;
    println!("{md}");
    Ok(())
}

#[test]
fn maps_are_cropped_like_the_frame() {
    // 2×4 map, crop rows 0..2, columns 2..4, back to 2×4.
    let map = [1u8, 2, 3, 4, 5, 6, 7, 8];
    assert_eq!(
        methods::crop_map(&map, 2, 4, (0, 2, 2, 2)),
        vec![3, 3, 4, 4, 7, 7, 8, 8]
    );
    assert_eq!(methods::crop_map(&map, 2, 4, (0, 0, 2, 4)), map.to_vec());
}

#[test]
fn stats_and_step_budget() {
    let s = downstream::Stat::of(&[1., 3.]);
    assert_eq!(s.mean, 2.);
    assert!((s.std - 2f32.sqrt()).abs() < 1e-6);
    assert_eq!(downstream::Stat::of(&[0.5]).std, 0.);
    assert!(downstream::Stat::of(&[]).mean.is_nan());
    let p = StudySizes::new(true, 0).policy;
    // 120 steps of batch 16: 48 samples take 40 epochs, 480 take 4.
    assert_eq!(p.epochs_for(48), 40);
    assert_eq!(p.epochs_for(480), 4);
    assert_eq!(p.epochs_for(100_000), 1);
}

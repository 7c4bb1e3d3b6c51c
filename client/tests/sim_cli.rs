//! The `parl-client sim` CLI, end to end.

use clap::Parser;
use parl_client::sim_cmd;
use parl_sim::dataset::ours;

#[derive(Debug, Parser)]
struct Cli {
    #[command(flatten)]
    sim: sim_cmd::SimArgs,
}

fn run(args: &[&str]) -> anyhow::Result<()> {
    let cli = Cli::try_parse_from(std::iter::once("sim").chain(args.iter().copied()))?;
    sim_cmd::run(cli.sim)
}

#[test]
fn generate_writes_a_readable_dataset() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("robot");
    let out_s = out.to_str().expect("utf-8 path");
    run(&[
        "generate", "--env", "harbour", "--frames", "7", "--seed", "2", "--out", out_s, "--height",
        "16", "--width", "32",
    ])?;
    let ds = ours::read(&out)?;
    assert_eq!(ds.len(), 7);
    assert_eq!(ds.resolution(), Some((16, 32)));
    assert!(
        ds.iter()
            .all(|s| s.environment == "harbour" && s.semantic.is_some())
    );

    let bal = dir.path().join("eval");
    run(&[
        "generate",
        "--env",
        "suburb",
        "--frames",
        "6",
        "--balanced",
        "--no-maps",
        "--out",
        bal.to_str().expect("utf-8 path"),
        "--height",
        "16",
        "--width",
        "32",
    ])?;
    let ds = ours::read(&bal)?;
    assert_eq!(
        ds.task_counts().values().copied().collect::<Vec<_>>(),
        vec![2, 2, 2]
    );
    assert!(
        ds.iter()
            .all(|s| s.semantic.is_none() && s.torque.is_some())
    );
    Ok(())
}

#[test]
fn unknown_environment_is_an_error_and_preview_writes_a_png() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let err = run(&["generate", "--env", "atlantis", "--out", "x"]).expect_err("unknown env");
    assert!(err.to_string().contains("suburb"), "{err}");
    let png = dir.path().join("grid.png");
    run(&[
        "preview",
        "--out",
        png.to_str().expect("utf-8 path"),
        "--height",
        "16",
        "--width",
        "32",
    ])?;
    let grid = image::open(&png)?;
    // 4 environments × 3 tasks rows of 16 + 2 px; 3 tiles of 32 + 2 gaps.
    assert_eq!((grid.width(), grid.height()), (3 * 32 + 4, 12 * 18));
    run(&["list"])?;
    Ok(())
}

#[test]
fn view_shares_outside_zero_to_one_are_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("data");
    let out = out.to_str().expect("utf-8 path");
    for (flag, value) in [("--side-views", "1.5"), ("--late-views", "-0.1")] {
        let arg = format!("{flag}={value}");
        let err = run(&["generate", "--env", "suburb", "--out", out, &arg])
            .expect_err("share outside [0, 1]");
        assert!(err.to_string().contains(flag), "{err}");
        assert!(
            !dir.path().join("data").exists(),
            "nothing written for {flag}"
        );
    }
}

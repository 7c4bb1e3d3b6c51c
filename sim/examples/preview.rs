//! Writes the preview grid: `cargo run -p parl-sim --example preview -- OUT.png [H W]`.
fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let out = args.get(1).map_or("preview.png", String::as_str);
    let h = args.get(2).map_or(Ok(64), |s| s.parse())?;
    let w = args.get(3).map_or(Ok(128), |s| s.parse())?;
    let grid = parl_sim::preview::preview_grid(&parl_sim::environments::all(), 1, h, w);
    grid.save(out)?;
    println!("wrote {out} ({}x{})", grid.width(), grid.height());
    Ok(())
}

//! Fuzz harness for every decoder a peer's bytes reach (not a test; stable
//! Rust, no cargo-fuzz): each target starts from valid seed inputs, mutates
//! them (bit flips, interesting integers over length fields, inserted,
//! deleted and repeated ranges, truncation, splices of two seeds) and feeds
//! the result the way the server does, uploads in pieces of random size.
//! A panic is caught, its input written to `fuzz-crash-<target>-<n>.bin`,
//! and fails the run; errors are the expected answer to bad bytes.
//!
//! Targets: the upload validators of a safetensors kind (against the round's
//! tensors), a map bundle (index, PNG members, class ids, frame limit and
//! size), an image set and the JSON kinds; the cloud's decoders of stored
//! bundles (map bundles at the round's size, image sets); FedAvg's inputs
//! (a safetensors update against the encoder's tensors, then every
//! aggregator with a claimed sample count of any size).
//!
//! Prints per target: executions, rejected, accepted, panics, execs/s.
//!
//! Run: `cargo bench -p parl-server --bench fuzz` (`-- --execs N --seed S
//! --max-len BYTES --only NAME` for other runs; inputs are at most the
//! longest seed plus 1 KiB unless `--max-len` says otherwise).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use image::{GrayImage, ImageBuffer, Luma};
use parl_dat::fedavg::{Aggregator, aggregate};
use parl_proto::v1::ArtifactKind;
use parl_server::round::steps::inputs;
use parl_server::validate::{ClassIds, ContentValidator, ModelSpecs, Rules};
use parl_test_support::{MapLayers, image_set, map_bundle_of, safetensors};
use rand::{Rng, RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The synthetic round's frame size (the tests' street layout is 16×32).
const H: u32 = 16;
const W: u32 = 32;

struct Args {
    execs: u64,
    seed: u64,
    max_len: usize,
    only: Option<String>,
}

fn args() -> Result<Args> {
    let mut args = Args {
        execs: 1_000_000,
        seed: 1,
        max_len: 0,
        only: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--execs" => args.execs = value()?.parse()?,
            "--seed" => args.seed = value()?.parse()?,
            "--max-len" => args.max_len = value()?.parse()?,
            "--only" => args.only = Some(value()?),
            // `cargo bench` passes this to every bench binary.
            "--bench" => {}
            other => bail!("unknown flag {other}"),
        }
    }
    Ok(args)
}

/// How bytes are fed to a decoder: `Ok` accepted, `Err` rejected; a panic
/// is a finding.
type Feed = Box<dyn Fn(&[u8], &mut ChaCha8Rng) -> Result<(), String>>;

/// One decoder under fuzz and its seed inputs.
struct Target {
    name: &'static str,
    seeds: Vec<Vec<u8>>,
    run: Feed,
}

fn maps(frames: usize) -> Vec<MapLayers> {
    (0..frames)
        .map(|i| {
            // Road and sidewalk, and one car (class 13) whose instance id is 13_001.
            let car = |x: u32| x > 20 + i as u32;
            let semantic = GrayImage::from_fn(W, H, |x, y| {
                Luma([if car(x) { 13 } else { ((y / 8) % 2) as u8 }])
            });
            let instance =
                ImageBuffer::from_fn(W, H, |x, _| Luma([if car(x) { 13_001 } else { 0 }]));
            (semantic, instance)
        })
        .collect()
}

/// An upload validator fed the way `receive_upload` feeds it: pieces of
/// random size, then `finish`.
fn upload_target(
    name: &'static str,
    kind: ArtifactKind,
    seeds: Vec<Vec<u8>>,
    specs: ModelSpecs,
) -> Target {
    let class_ids = ClassIds::default();
    Target {
        name,
        seeds,
        run: Box::new(move |bytes, rng| {
            let rules = Rules {
                specs: &specs,
                class_ids: &class_ids,
                max_bundle_frames: 64,
            };
            let mut validator =
                ContentValidator::new(kind, bytes.len() as u64, rules).ok_or("no validator")?;
            let mut rest = bytes;
            while !rest.is_empty() {
                let piece = rng.random_range(1..=rest.len().min(1024));
                validator.feed(&rest[..piece]).map_err(|e| e.to_string())?;
                rest = &rest[piece..];
            }
            validator.finish().map_err(|e| e.to_string())
        }),
    }
}

fn targets() -> Result<Vec<Target>> {
    let specs = ModelSpecs::for_model("tiny", "tiny", H, W).map_err(anyhow::Error::msg)?;
    let encoder_specs = specs
        .for_kind(ArtifactKind::EncoderUpdate)
        .context("encoder specs")?
        .clone();
    // A valid encoder update: every required tensor at its shape.
    let shapes: Vec<(String, Vec<u64>)> = encoder_specs
        .iter()
        .map(|(name, shape)| (name.clone(), shape.clone()))
        .collect();
    let named: Vec<(&str, &[u64])> = shapes
        .iter()
        .map(|(n, s)| (n.as_str(), s.as_slice()))
        .collect();
    let encoder = safetensors(&named);
    let bundles = vec![map_bundle_of(H, W, maps(1)), map_bundle_of(H, W, maps(2))];
    let images = vec![image_set(1), image_set(3)];
    let json = vec![
        br#"{"loss": 0.5, "epochs": 3, "name": "suburb", "ok": true}"#.to_vec(),
        br#"{"frames": {"turn": 12, "obstacle": 0}, "mean": [0.1, 0.2]}"#.to_vec(),
    ];
    let dat_specs: parl_dat::checkpoint::TensorSpecs = encoder_specs
        .iter()
        .map(|(n, s)| (n.clone(), s.iter().map(|&d| d as usize).collect()))
        .collect();
    Ok(vec![
        upload_target(
            "upload: safetensors (encoder update)",
            ArtifactKind::EncoderUpdate,
            vec![encoder.clone()],
            specs.clone(),
        ),
        upload_target(
            "upload: map bundle",
            ArtifactKind::MapBundle,
            bundles.clone(),
            specs.clone(),
        ),
        upload_target(
            "upload: image set",
            ArtifactKind::GeneratedImageSet,
            images.clone(),
            specs.clone(),
        ),
        upload_target(
            "upload: metrics JSON",
            ArtifactKind::Metrics,
            json.clone(),
            specs.clone(),
        ),
        upload_target(
            "upload: dataset stats JSON",
            ArtifactKind::DatasetStats,
            json,
            specs,
        ),
        Target {
            name: "cloud: stored map bundle",
            seeds: bundles,
            run: Box::new(|bytes, _| {
                inputs::decode_maps(bytes, H, W, "fuzz")
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        },
        Target {
            name: "cloud: stored image set",
            seeds: images,
            run: Box::new(|bytes, _| {
                inputs::decode_images(bytes, 2, 2, "fuzz")
                    .map(drop)
                    .map_err(|e| e.to_string())
            }),
        },
        Target {
            name: "cloud: FedAvg inputs",
            seeds: vec![encoder],
            run: Box::new(move |bytes, rng| {
                let update =
                    inputs::parameters(&dat_specs, bytes, "fuzz").map_err(|e| e.to_string())?;
                let claims = [0, 1, rng.next_u64(), u64::MAX];
                let updates: Vec<_> = claims.iter().map(|&n| (update.clone(), n)).collect();
                for how in [
                    Aggregator::Mean,
                    Aggregator::Median,
                    Aggregator::TrimmedMean,
                ] {
                    aggregate(&updates, how).map_err(|e| e.to_string())?;
                }
                Ok(())
            }),
        },
    ])
}

/// Little-endian integers worth writing over a length or count field.
const INTERESTING: [u64; 10] = [
    0,
    1,
    0x7f,
    0xff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    1 << 32,
    i64::MAX as u64,
    u64::MAX,
];

/// One to four mutations of a seed (or of two seeds spliced).
fn mutate(seeds: &[Vec<u8>], rng: &mut ChaCha8Rng, max_len: usize) -> Vec<u8> {
    let mut bytes = seeds[rng.random_range(0..seeds.len())].clone();
    for _ in 0..rng.random_range(1..=4) {
        let len = bytes.len();
        match rng.random_range(0..8) {
            0 if len > 0 => {
                let at = rng.random_range(0..len);
                bytes[at] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let at = rng.random_range(0..len);
                bytes[at] = [0, 0xff, 0x7f, 0x80, b'{', b'"', b'0'][rng.random_range(0..7)];
            }
            2 if len >= 8 => {
                let at = rng.random_range(0..=len - 8);
                let value = INTERESTING[rng.random_range(0..INTERESTING.len())];
                let width = [1, 2, 4, 8][rng.random_range(0..4)];
                bytes[at..at + width].copy_from_slice(&value.to_le_bytes()[..width]);
            }
            3 => {
                let at = rng.random_range(0..=len);
                let n = rng.random_range(1..=16);
                let insert: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                bytes.splice(at..at, insert);
            }
            4 if len > 0 => {
                let at = rng.random_range(0..len);
                let end = (at + rng.random_range(1..=64)).min(len);
                bytes.drain(at..end);
            }
            5 if len > 0 => {
                let at = rng.random_range(0..len);
                let end = (at + rng.random_range(1..=64)).min(len);
                let copy = bytes[at..end].to_vec();
                let to = rng.random_range(0..=bytes.len());
                bytes.splice(to..to, copy);
            }
            6 if len > 0 => bytes.truncate(rng.random_range(0..len)),
            7 => {
                let other = &seeds[rng.random_range(0..seeds.len())];
                let cut = rng.random_range(0..=bytes.len());
                let from = rng.random_range(0..=other.len());
                bytes.truncate(cut);
                bytes.extend_from_slice(&other[from..]);
            }
            _ => {}
        }
    }
    bytes.truncate(max_len.max(1));
    bytes
}

fn main() -> Result<()> {
    let args = args()?;
    // Panics are findings, counted below; their default report would flood stderr.
    std::panic::set_hook(Box::new(|_| {}));
    println!(
        "| target | executions | rejected | accepted | panics | execs/s |\n|---|---:|---:|---:|---:|---:|"
    );
    let mut panics = 0;
    for target in targets()? {
        if args
            .only
            .as_deref()
            .is_some_and(|only| !target.name.contains(only))
        {
            continue;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
        for (i, seed) in target.seeds.iter().enumerate() {
            if let Err(error) = (target.run)(seed, &mut rng) {
                bail!(
                    "{}: seed {i} is refused ({error}); fix the seed",
                    target.name
                );
            }
        }
        let longest = target.seeds.iter().map(Vec::len).max().unwrap_or(0);
        let max_len = if args.max_len > 0 {
            args.max_len
        } else {
            longest + 1024
        };
        let (mut rejected, mut accepted, mut found) = (0u64, 0u64, 0u64);
        let started = Instant::now();
        for i in 0..args.execs {
            // Every 64th input is a seed itself: the accepting path stays covered.
            let input = if i % 64 == 0 {
                target.seeds[(i / 64) as usize % target.seeds.len()].clone()
            } else {
                mutate(&target.seeds, &mut rng, max_len)
            };
            match catch_unwind(AssertUnwindSafe(|| (target.run)(&input, &mut rng))) {
                Ok(Ok(())) => accepted += 1,
                Ok(Err(_)) => rejected += 1,
                Err(_) => {
                    let file = format!(
                        "fuzz-crash-{}-{found}.bin",
                        target.name.replace([' ', ':', '(', ')'], "_")
                    );
                    std::fs::write(&file, &input)?;
                    eprintln!("{}: panic, input in {file}", target.name);
                    found += 1;
                }
            }
        }
        let seconds = started.elapsed().as_secs_f64();
        println!(
            "| {} | {} | {rejected} | {accepted} | {found} | {:.0} |",
            target.name,
            args.execs,
            args.execs as f64 / seconds
        );
        panics += found;
    }
    if panics > 0 {
        bail!("{panics} inputs made a decoder panic");
    }
    Ok(())
}

//! Training-step and per-layer benchmarks of `parl_dat::ops` with the fast kernels and with
//! Candle's own ops, on networks that mirror `bench/torch_reference.py` layer for layer.
//!
//! cargo run --release -p parl-dat --example ops_bench -- step gen   [--steps N --repeats R --warmup W]
//! cargo run --release -p parl-dat --example ops_bench -- step pilot
//! cargo run --release -p parl-dat --example ops_bench -- step gen_d
//! cargo run --release -p parl-dat --example ops_bench -- layers
//!
//! `PARL_OPS=fast|candle` picks the backend (`--backend` overrides); threads come from
//! `RAYON_NUM_THREADS` (default: all cores). Prints `RESULT` lines in the Python script's format.

#![allow(clippy::unit_arg)]

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use parl_dat::ops::{self, Backend, ConvParams};
use parl_dat::optim::{Adam, AdamConfig};

/// Forward convolution FLOPs executed (2·MACs), counted by [`Conv`] as it runs.
static FWD_FLOPS: AtomicU64 = AtomicU64::new(0);

const INIT: Init = Init::Randn {
    mean: 0.,
    stdev: 0.02,
};

/// A conv or transposed conv that counts its forward FLOPs.
struct Conv {
    inner: Box<dyn Module>,
    c_in: usize,
    c_out: usize,
    k: usize,
    transposed: bool,
}

impl Conv {
    fn new(vb: VarBuilder, c_in: usize, c_out: usize, k: usize, p: ConvParams) -> Result<Self> {
        let inner = ops::Conv2d::new(c_in, c_out, k, p, true, INIT, vb)?;
        Ok(Self {
            inner: Box::new(inner),
            c_in,
            c_out,
            k,
            transposed: false,
        })
    }
    fn transposed(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        k: usize,
        p: ConvParams,
    ) -> Result<Self> {
        let inner = ops::ConvTranspose2d::new(c_in, c_out, k, p, true, INIT, vb)?;
        Ok(Self {
            inner: Box::new(inner),
            c_in,
            c_out,
            k,
            transposed: true,
        })
    }
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let ys = self.inner.forward(xs)?;
        // Counted on the input side for transposed convs, as torch_reference.py does.
        let (b, _, h, w) = if self.transposed {
            xs.dims4()?
        } else {
            ys.dims4()?
        };
        let f = 2 * b * self.c_out * h * w * self.c_in * self.k * self.k;
        FWD_FLOPS.fetch_add(f as u64, Ordering::Relaxed);
        Ok(ys)
    }
}

/// torch_reference.py's `Generator` (zero padding, GroupNorm(C, C) = instance norm).
struct Generator {
    c_in: Conv,
    down: Vec<Conv>,
    res: Vec<(Conv, Conv)>,
    up: Vec<Conv>,
    c_out: Conv,
}

impl Generator {
    fn new(vb: VarBuilder, ngf: usize, n_res: usize) -> Result<Self> {
        let mut c = ngf;
        let c_in = Conv::new(vb.pp("c_in"), 12, ngf, 7, ConvParams::new(1, 3))?;
        let mut down = Vec::new();
        for i in 0..2 {
            down.push(Conv::new(
                vb.pp(format!("down{i}")),
                c,
                c * 2,
                3,
                ConvParams::new(2, 1),
            )?);
            c *= 2;
        }
        let mut res = Vec::new();
        for i in 0..n_res {
            let a = Conv::new(vb.pp(format!("res{i}a")), c, c, 3, ConvParams::new(1, 1))?;
            let b = Conv::new(vb.pp(format!("res{i}b")), c, c, 3, ConvParams::new(1, 1))?;
            res.push((a, b));
        }
        let mut up = Vec::new();
        for i in 0..2 {
            let p = ConvParams::new(2, 1).with_output_padding(1);
            up.push(Conv::transposed(vb.pp(format!("up{i}")), c, c / 2, 3, p)?);
            c /= 2;
        }
        let c_out = Conv::new(vb.pp("c_out"), ngf, 3, 7, ConvParams::new(1, 3))?;
        Ok(Self {
            c_in,
            down,
            res,
            up,
            c_out,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let norm_relu =
            |t: Tensor| -> Result<Tensor> { Ok(ops::instance_norm_act(&t, 1e-5, None)?) };
        let mut h = norm_relu(self.c_in.forward(x)?)?;
        for c in &self.down {
            h = norm_relu(c.forward(&h)?)?;
        }
        for (a, b) in &self.res {
            let r = norm_relu(a.forward(&h)?)?;
            h = (h + ops::instance_norm(&b.forward(&r)?, 1e-5)?)?;
        }
        for u in &self.up {
            h = norm_relu(u.forward(&h)?)?;
        }
        Ok(ops::tanh(&self.c_out.forward(&h)?)?)
    }
}

/// torch_reference.py's `PilotNet`.
struct PilotNet {
    convs: Vec<Conv>,
    fcs: Vec<candle_nn::Linear>,
}

impl PilotNet {
    fn new(vb: VarBuilder) -> Result<Self> {
        let spec = [
            (3, 24, 5, 2),
            (24, 36, 5, 2),
            (36, 48, 5, 2),
            (48, 64, 3, 1),
            (64, 64, 3, 1),
        ];
        let convs = spec
            .iter()
            .enumerate()
            .map(|(i, &(ci, co, k, s))| {
                Conv::new(vb.pp(format!("c{i}")), ci, co, k, ConvParams::new(s, 0))
            })
            .collect::<Result<_>>()?;
        let fcs = [(576, 100), (100, 50), (50, 10), (10, 1)]
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| candle_nn::linear(a, b, vb.pp(format!("fc{i}"))))
            .collect::<candle_core::Result<_>>()?;
        Ok(Self { convs, fcs })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for c in &self.convs {
            h = ops::relu(&c.forward(&h)?)?;
        }
        h = h.flatten_from(1)?;
        for (i, l) in self.fcs.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.fcs.len() {
                h = ops::relu(&h)?;
            }
        }
        Ok(h)
    }
}

/// Pix2PixHD's `NLayerDiscriminator` (kernel 4, padding 2, 3 layers): returns every
/// layer's activation, the last being the patch map.
struct PatchGan {
    convs: Vec<Conv>,
}

impl PatchGan {
    fn new(vb: VarBuilder, c_in: usize, ndf: usize) -> Result<Self> {
        let spec = [
            (c_in, ndf, 2),
            (ndf, 2 * ndf, 2),
            (2 * ndf, 4 * ndf, 2),
            (4 * ndf, 8 * ndf, 1),
            (8 * ndf, 1, 1),
        ];
        let convs = spec
            .iter()
            .enumerate()
            .map(|(i, &(ci, co, s))| {
                Conv::new(vb.pp(format!("l{i}")), ci, co, 4, ConvParams::new(s, 2))
            })
            .collect::<Result<_>>()?;
        Ok(Self { convs })
    }

    fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let mut feats = Vec::new();
        let mut h = x.clone();
        let last = self.convs.len() - 1;
        for (i, c) in self.convs.iter().enumerate() {
            h = c.forward(&h)?;
            if i > 0 && i < last {
                h = ops::instance_norm_act(&h, 1e-5, Some(0.2))?;
            } else if i < last {
                h = ops::leaky_relu(&h, 0.2)?;
            }
            feats.push(h.clone());
        }
        Ok(feats)
    }
}

/// Three PatchGANs on the input downsampled by AvgPool(3, 2, 1, count_include_pad=False).
struct MultiScaleD {
    scales: Vec<PatchGan>,
}

impl MultiScaleD {
    fn forward(&self, x: &Tensor) -> Result<Vec<Vec<Tensor>>> {
        let mut x = x.clone();
        let mut out = Vec::new();
        for (i, d) in self.scales.iter().enumerate() {
            if i > 0 {
                x = ops::avg_pool2d(&x, 3, 2, 1)?;
            }
            out.push(d.forward(&x)?);
        }
        Ok(out)
    }
}

fn mse_to(x: &Tensor, target: f64) -> Result<Tensor> {
    Ok(x.affine(1., -target)?.sqr()?.mean_all()?)
}

struct Timing {
    fwd: f64,
    bwd: f64,
    opt: f64,
}

fn time<T>(f: impl FnOnce() -> Result<T>) -> Result<(T, f64)> {
    let t = Instant::now();
    let r = f()?;
    Ok((r, t.elapsed().as_secs_f64()))
}

/// One network's step function; returns forward / backward / optimiser seconds.
type Step = Box<dyn FnMut() -> Result<Timing>>;

/// PARL's Adam (fused in-place update with the fast ops), as the models train with.
fn adam(vm: &VarMap, lr: f64, beta1: f64, weight_decay: f64) -> Result<Adam> {
    let cfg = AdamConfig {
        lr,
        beta1,
        beta2: 0.999,
        eps: 1e-8,
        weight_decay,
    };
    Ok(Adam::new(&[("p", vm)], cfg)?)
}

fn rand_uniform(dims: &[usize], lo: f32, hi: f32) -> Result<Tensor> {
    Ok(Tensor::rand(lo, hi, dims, &Device::Cpu)?)
}

fn one_hot_labels(n: usize, classes: usize, h: usize, w: usize) -> Result<Tensor> {
    let idx = Tensor::rand(0f32, classes as f32, (n, 1, h, w), &Device::Cpu)?.floor()?;
    let cls = Tensor::arange(0u32, classes as u32, &Device::Cpu)?
        .to_dtype(DType::F32)?
        .reshape((1, classes, 1, 1))?;
    Ok(idx.broadcast_eq(&cls)?.to_dtype(DType::F32)?)
}

fn gen_step() -> Result<Step> {
    let vm = VarMap::new();
    let g = Generator::new(
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        32,
        4,
    )?;
    let mut opt = adam(&vm, 1e-4, 0.9, 0.01)?;
    let x = one_hot_labels(8, 12, 64, 128)?;
    let target = rand_uniform(&[8, 3, 64, 128], -1., 1.)?;
    Ok(Box::new(move || {
        let (loss, fwd) = time(|| {
            let loss = ops::mean_abs_diff(&g.forward(&x)?, &target)?;
            loss.to_scalar::<f32>()?;
            Ok(loss)
        })?;
        let (grads, bwd) = time(|| Ok(loss.backward()?))?;
        let ((), opt_s) = time(|| Ok(opt.step(&grads)?))?;
        Ok(Timing {
            fwd,
            bwd,
            opt: opt_s,
        })
    }))
}

fn pilot_step() -> Result<Step> {
    let vm = VarMap::new();
    let net = PilotNet::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let mut opt = adam(&vm, 1e-4, 0.9, 0.01)?;
    let x = rand_uniform(&[32, 3, 64, 128], 0., 1.)?;
    let target = rand_uniform(&[32, 1], -1., 1.)?;
    Ok(Box::new(move || {
        let (loss, fwd) = time(|| {
            let loss = (net.forward(&x)? - &target)?.sqr()?.mean_all()?;
            loss.to_scalar::<f32>()?;
            Ok(loss)
        })?;
        let (grads, bwd) = time(|| Ok(loss.backward()?))?;
        let ((), opt_s) = time(|| Ok(opt.step(&grads)?))?;
        Ok(Timing {
            fwd,
            bwd,
            opt: opt_s,
        })
    }))
}

/// Pix2PixHD's step: D on (label, fake.detach()) and (label, real) with LSGAN, then G with
/// LSGAN + feature matching (weight (1/num_D)·(4/(n_layers+1))·10) against the real
/// features of the D pass; Adam lr 2e-4, β1 0.5 for both.
fn gen_d_step() -> Result<Step> {
    let (vm_g, vm_d) = (VarMap::new(), VarMap::new());
    let g = Generator::new(
        VarBuilder::from_varmap(&vm_g, DType::F32, &Device::Cpu),
        32,
        4,
    )?;
    let vb_d = VarBuilder::from_varmap(&vm_d, DType::F32, &Device::Cpu);
    let d = MultiScaleD {
        scales: (0..3)
            .map(|i| PatchGan::new(vb_d.pp(format!("d{i}")), 15, 32))
            .collect::<Result<_>>()?,
    };
    let mut opt_g = adam(&vm_g, 2e-4, 0.5, 0.)?;
    let mut opt_d = adam(&vm_d, 2e-4, 0.5, 0.)?;
    let label = one_hot_labels(8, 12, 64, 128)?;
    let real = rand_uniform(&[8, 3, 64, 128], -1., 1.)?;
    let real_in = Tensor::cat(&[&label, &real], 1)?;
    let (num_d, n_layers, lambda) = (3., 3., 10.);
    let fm_weight = (1. / num_d) * (4. / (n_layers + 1.)) * lambda;
    Ok(Box::new(move || {
        let mut t = Timing {
            fwd: 0.,
            bwd: 0.,
            opt: 0.,
        };
        // Discriminator.
        let ((fake, loss_d, real_feats), f) = time(|| {
            let fake = g.forward(&label)?;
            let fake_in = Tensor::cat(&[&label, &fake.detach()], 1)?;
            let pf = d.forward(&fake_in)?;
            let pr = d.forward(&real_in)?;
            let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
            for (f, r) in pf.iter().zip(&pr) {
                let l = (mse_to(f.last().context("scale")?, 0.)?
                    + mse_to(r.last().context("scale")?, 1.)?)?;
                loss = (loss + (l * 0.5)?)?;
            }
            loss.to_scalar::<f32>()?;
            let real_feats: Vec<Vec<Tensor>> = pr
                .iter()
                .map(|s| s.iter().map(|t| t.detach()).collect())
                .collect();
            Ok((fake, loss, real_feats))
        })?;
        t.fwd += f;
        let (grads, b) = time(|| Ok(loss_d.backward()?))?;
        t.bwd += b;
        let ((), o) = time(|| Ok(opt_d.step(&grads)?))?;
        t.opt += o;
        // Generator.
        let (loss_g, f) = time(|| {
            let pf = d.forward(&Tensor::cat(&[&label, &fake], 1)?)?;
            let mut loss = Tensor::zeros((), DType::F32, &Device::Cpu)?;
            for (fs, rs) in pf.iter().zip(&real_feats) {
                loss = (loss + mse_to(fs.last().context("scale")?, 1.)?)?;
                for (a, b) in fs.iter().zip(rs).take(fs.len() - 1) {
                    loss = (loss + (ops::mean_abs_diff(a, b)? * fm_weight)?)?;
                }
            }
            loss.to_scalar::<f32>()?;
            Ok(loss)
        })?;
        t.fwd += f;
        let (grads, b) = time(|| Ok(loss_g.backward()?))?;
        t.bwd += b;
        let ((), o) = time(|| Ok(opt_g.step(&grads)?))?;
        t.opt += o;
        Ok(t)
    }))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

struct Args {
    steps: usize,
    repeats: usize,
    warmup: usize,
}

fn run_steps(net: &str, a: &Args) -> Result<()> {
    let mut step = match net {
        "gen" => gen_step()?,
        "pilot" => pilot_step()?,
        "gen_d" => gen_d_step()?,
        other => bail!("unknown net {other} (gen, pilot, gen_d)"),
    };
    for _ in 0..a.warmup {
        step()?;
    }
    FWD_FLOPS.store(0, Ordering::Relaxed);
    step()?;
    let fwd_flops = FWD_FLOPS.load(Ordering::Relaxed) as f64;
    let (mut rates, mut tf, mut tb, mut to) = (vec![], vec![], vec![], vec![]);
    let mut cpu_ms = vec![];
    for r in 0..a.repeats {
        let (mut sf, mut sb, mut so) = (0., 0., 0.);
        let cpu0 = process_cpu_seconds();
        let t = Instant::now();
        for _ in 0..a.steps {
            let s = step()?;
            sf += s.fwd;
            sb += s.bwd;
            so += s.opt;
        }
        let dt = t.elapsed().as_secs_f64();
        rates.push(a.steps as f64 / dt);
        let n = a.steps as f64;
        if let (Some(c0), Some(c1)) = (cpu0, process_cpu_seconds()) {
            cpu_ms.push((c1 - c0) / n * 1e3);
        }
        tf.push(sf / n * 1e3);
        tb.push(sb / n * 1e3);
        to.push(so / n * 1e3);
        eprintln!("[{net}] repeat {r}: {} steps in {dt:.3}s", a.steps);
    }
    let sps = median(rates.clone());
    let step_flops = 3. * fwd_flops;
    let backend = match ops::backend() {
        Backend::Fast => format!("fast-{:?}", ops::fast::gemm::engine()),
        Backend::Candle => "candle".into(),
    };
    let cpu = if cpu_ms.is_empty() {
        f64::NAN
    } else {
        median(cpu_ms)
    };
    println!(
        "RESULT framework=candle-{backend} net={net} threads={} steps_per_s={sps:.3} ms_per_step={:.1} cpu_ms_per_step={cpu:.1} fwd_ms={:.1} bwd_ms={:.1} opt_ms={:.1} fwd_gflop={:.3} step_gflop={:.3} gflops={:.2} repeats={:?}",
        parl_dat::ops::fast::threads(),
        1e3 / sps,
        median(tf),
        median(tb),
        median(to),
        fwd_flops / 1e9,
        step_flops / 1e9,
        step_flops * sps / 1e9,
        rates
            .iter()
            .map(|r| (r * 1000.).round() / 1000.)
            .collect::<Vec<_>>()
    );
    Ok(())
}

/// CPU seconds (user + system, all threads) this process has used so far, from
/// `/proc/self/stat` (clock ticks of 1/100 s); `None` where that file is unreadable.
///
/// Reported per step next to wall time: on a machine loaded by other jobs the CPU time of a
/// 1-thread run barely moves while its wall time swings with the load.
fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = stat.get(stat.rfind(')')? + 2..)?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| fields.get(i)?.parse::<f64>().ok();
    Some((ticks(11)? + ticks(12)?) / CLOCK_TICKS_PER_S)
}

/// `sysconf(_SC_CLK_TCK)` on every Linux target Rust supports.
const CLOCK_TICKS_PER_S: f64 = 100.;

/// Median seconds of `f` over `reps` runs after one warm-up.
fn time_median(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut v = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64());
    }
    Ok(median(v))
}

/// Forward, input-gradient and weight-gradient time of single convolutions, fast kernels
/// against Candle's ops (the calls Candle's backprop makes for `Conv2D`).
fn run_layers() -> Result<()> {
    use parl_dat::ops::fast::conv::{ConvForward, ConvInputGrad, ConvWeightGrad};
    // (name, b, c_in, c_out, h, w, k, stride, pad)
    let layers = [
        ("gen c_in 7x7 12->32 @64x128", 8, 12, 32, 64, 128, 7, 1, 3),
        ("gen down1 3x3 s2 32->64", 8, 32, 64, 64, 128, 3, 2, 1),
        ("gen res 3x3 128->128 @16x32", 8, 128, 128, 16, 32, 3, 1, 1),
        ("gen c_out 7x7 32->3 @64x128", 8, 32, 3, 64, 128, 7, 1, 3),
        (
            "patchgan l3 4x4 128->256 @9x17",
            8,
            128,
            256,
            9,
            17,
            4,
            1,
            2,
        ),
        (
            "patchgan head 4x4 256->1 @10x18",
            8,
            256,
            1,
            10,
            18,
            4,
            1,
            2,
        ),
        ("pilot c1 5x5 s2 3->24", 32, 3, 24, 64, 128, 5, 2, 0),
    ];
    println!(
        "| layer | ours fwd ms | ours dX ms | ours dW ms | Candle fwd ms | Candle dX ms | Candle dW ms |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (name, b, ci, co, h, w, k, s, p) in layers {
        let x = rand_uniform(&[b, ci, h, w], -1., 1.)?;
        let wt = rand_uniform(&[co, ci, k, k], -0.1, 0.1)?;
        let fwd = ConvForward { stride: s, pad: p };
        let y = x.apply_op2_no_bwd(&wt, &fwd)?;
        let (_, _, oh, ow) = y.dims4()?;
        let dy = rand_uniform(&[b, co, oh, ow], -1., 1.)?;
        let reps = 5;
        let ours_f = time_median(reps, || Ok(drop(x.apply_op2_no_bwd(&wt, &fwd)?)))?;
        let ig = ConvInputGrad {
            stride: s,
            pad: p,
            h,
            w,
        };
        let ours_dx = time_median(reps, || Ok(drop(dy.apply_op2_no_bwd(&wt, &ig)?)))?;
        let wg = ConvWeightGrad {
            stride: s,
            pad: p,
            k,
        };
        let ours_dw = time_median(reps, || Ok(drop(x.apply_op2_no_bwd(&dy, &wg)?)))?;
        let c_f = time_median(reps, || Ok(drop(x.conv2d(&wt, p, s, 1, 1)?)))?;
        let out_size = (oh - 1) * s + k - 2 * p;
        let c_dx = time_median(reps, || {
            Ok(drop(dy.conv_transpose2d(&wt, p, h - out_size, s, 1)?))
        })?;
        let c_dw = time_median(reps, || {
            let g = x
                .transpose(0, 1)?
                .conv2d(&dy.transpose(0, 1)?, p, 1, s, 1)?
                .transpose(0, 1)?;
            drop(g.narrow(2, 0, k)?.narrow(3, 0, k)?);
            Ok(())
        })?;
        let ms = |v: f64| v * 1e3;
        println!(
            "| {name} (b{b}) | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            ms(ours_f),
            ms(ours_dx),
            ms(ours_dw),
            ms(c_f),
            ms(c_dx),
            ms(c_dw)
        );
    }
    Ok(())
}

fn main() -> Result<()> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let mut a = Args {
        steps: 10,
        repeats: 3,
        warmup: 2,
    };
    let mut pos = Vec::new();
    let mut it = argv.iter();
    while let Some(s) = it.next() {
        let mut val = || it.next().context("missing value").map(|v| v.to_string());
        match s.as_str() {
            "--steps" => a.steps = val()?.parse()?,
            "--repeats" => a.repeats = val()?.parse()?,
            "--warmup" => a.warmup = val()?.parse()?,
            "--backend" => ops::set_backend(match val()?.as_str() {
                "candle" => Backend::Candle,
                _ => Backend::Fast,
            }),
            other => pos.push(other.to_string()),
        }
    }
    match pos.iter().map(String::as_str).collect::<Vec<_>>()[..] {
        ["step", net] => run_steps(net, &a),
        ["layers"] => run_layers(),
        _ => bail!(
            "usage: ops_bench step gen|pilot|gen_d [--steps N --repeats R --warmup W --backend fast|candle] | ops_bench layers"
        ),
    }
}

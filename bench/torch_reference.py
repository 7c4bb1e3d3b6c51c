"""PyTorch CPU training-step reference for side-by-side comparison with PARL's Candle models.

python torch_reference.py gen   [--steps N] [--repeats R] [--warmup W] [--up convt|nearest] [--norm 1|0] [--threads T]
python torch_reference.py pilot [--steps N] [--repeats R] [--warmup W] [--threads T]
python torch_reference.py gen_d [--steps N] [--repeats R] [--warmup W] [--threads T]

`gen_d` is a Pix2PixHD-style GAN step: the `gen` generator plus a 3-scale PatchGAN
discriminator (kernel 4, padding 2, ndf 32, 3 layers, instance norm, LeakyReLU 0.2, AvgPool(3, 2,
1, count_include_pad=False) between scales) on (label, image); LSGAN for D (0.5·(fake + real))
and G, feature matching weight (1/3)·(4/4)·10; Adam lr 2e-4, betas (0.5, 0.999). It mirrors
`dat/examples/ops_bench.rs step gen_d` layer for layer.
"""
import argparse, resource, statistics, sys, time
import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_flops(n, cin, cout, ho, wo, k):
    return 2.0 * n * cout * ho * wo * cin * k * k


class Norm(nn.Module):
    # Instance norm expressed as GroupNorm(C, C) -- the same op candle-nn offers.
    def __init__(self, c, on):
        super().__init__()
        self.n = nn.GroupNorm(c, c, eps=1e-5) if on else nn.Identity()

    def forward(self, x):
        return self.n(x)


class Generator(nn.Module):
    def __init__(self, ngf=32, n_res=4, up_nearest=False, norm=True):
        super().__init__()
        self.up_nearest = up_nearest
        self.c_in = nn.Conv2d(12, ngf, 7, padding=3)
        self.n_in = Norm(ngf, norm)
        c = ngf
        self.down = nn.ModuleList()
        for _ in range(2):
            self.down.append(nn.ModuleList([nn.Conv2d(c, c * 2, 3, stride=2, padding=1), Norm(c * 2, norm)]))
            c *= 2
        self.res = nn.ModuleList()
        for _ in range(n_res):
            self.res.append(nn.ModuleList([nn.Conv2d(c, c, 3, padding=1), Norm(c, norm),
                                           nn.Conv2d(c, c, 3, padding=1), Norm(c, norm)]))
        self.up = nn.ModuleList()
        for _ in range(2):
            if up_nearest:
                u = nn.Conv2d(c, c // 2, 3, padding=1)
            else:
                u = nn.ConvTranspose2d(c, c // 2, 3, stride=2, padding=1, output_padding=1)
            self.up.append(nn.ModuleList([u, Norm(c // 2, norm)]))
            c //= 2
        self.c_out = nn.Conv2d(ngf, 3, 7, padding=3)

    def forward(self, x):
        h = F.relu(self.n_in(self.c_in(x)))
        for c, n in self.down:
            h = F.relu(n(c(h)))
        for a, an, b, bn in self.res:
            r = F.relu(an(a(h)))
            h = h + bn(b(r))
        for u, n in self.up:
            if self.up_nearest:
                h = F.interpolate(h, scale_factor=2, mode="nearest")
            h = F.relu(n(u(h)))
        return torch.tanh(self.c_out(h))


def gen_fwd_flops(n, h, w, ngf, n_res, up_nearest):
    f = conv_flops(n, 12, ngf, h, w, 7)
    f += conv_flops(n, ngf, ngf * 2, h // 2, w // 2, 3)
    f += conv_flops(n, ngf * 2, ngf * 4, h // 4, w // 4, 3)
    f += n_res * 2 * conv_flops(n, ngf * 4, ngf * 4, h // 4, w // 4, 3)
    if up_nearest:
        f += conv_flops(n, ngf * 4, ngf * 2, h // 2, w // 2, 3)
        f += conv_flops(n, ngf * 2, ngf, h, w, 3)
    else:
        f += conv_flops(n, ngf * 4, ngf * 2, h // 4, w // 4, 3)
        f += conv_flops(n, ngf * 2, ngf, h // 2, w // 2, 3)
    f += conv_flops(n, ngf, 3, h, w, 7)
    return f


class PilotNet(nn.Module):
    def __init__(self):
        super().__init__()
        spec = [(3, 24, 5, 2), (24, 36, 5, 2), (36, 48, 5, 2), (48, 64, 3, 1), (64, 64, 3, 1)]
        self.convs = nn.ModuleList([nn.Conv2d(ci, co, k, stride=s) for ci, co, k, s in spec])
        self.fcs = nn.ModuleList([nn.Linear(a, b) for a, b in [(576, 100), (100, 50), (50, 10), (10, 1)]])

    def forward(self, x):
        for c in self.convs:
            x = F.relu(c(x))
        x = x.flatten(1)
        for i, l in enumerate(self.fcs):
            x = l(x)
            if i + 1 < len(self.fcs):
                x = F.relu(x)
        return x


def pilot_fwd_flops(n):
    f = conv_flops(n, 3, 24, 30, 62, 5) + conv_flops(n, 24, 36, 13, 29, 5) + conv_flops(n, 36, 48, 5, 13, 5)
    f += conv_flops(n, 48, 64, 3, 11, 3) + conv_flops(n, 64, 64, 1, 9, 3)
    f += 2.0 * n * (576 * 100 + 100 * 50 + 50 * 10 + 10)
    return f


class NLayerD(nn.Module):
    def __init__(self, c_in, ndf=32):
        super().__init__()
        spec = [(c_in, ndf, 2), (ndf, 2 * ndf, 2), (2 * ndf, 4 * ndf, 2), (4 * ndf, 8 * ndf, 1), (8 * ndf, 1, 1)]
        self.convs = nn.ModuleList([nn.Conv2d(ci, co, 4, stride=s, padding=2) for ci, co, s in spec])
        self.norms = nn.ModuleList([nn.Identity()] + [nn.InstanceNorm2d(co) for _, co, _ in spec[1:-1]])

    def forward(self, x):
        feats = []
        last = len(self.convs) - 1
        for i, c in enumerate(self.convs):
            x = c(x)
            if i < last:
                x = F.leaky_relu(self.norms[i](x), 0.2)
            feats.append(x)
        return feats


class MultiScaleD(nn.Module):
    def __init__(self, c_in, ndf=32, n=3):
        super().__init__()
        self.ds = nn.ModuleList([NLayerD(c_in, ndf) for _ in range(n)])
        self.pool = nn.AvgPool2d(3, stride=2, padding=1, count_include_pad=False)

    def forward(self, x):
        out = []
        for i, d in enumerate(self.ds):
            if i > 0:
                x = self.pool(x)
            out.append(d(x))
        return out


def count_conv_flops(model, run):
    """Forward conv FLOPs of one call of `run` (transposed convs counted on the input side)."""
    total = [0.0]

    def hook(m, inp, out):
        k = m.kernel_size[0] * m.kernel_size[1]
        if isinstance(m, nn.ConvTranspose2d):
            n, _, h, w = inp[0].shape
        else:
            n, _, h, w = out.shape
        total[0] += 2.0 * n * m.out_channels * h * w * m.in_channels * k

    hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    run()
    for h in hs:
        h.remove()
    return total[0]


def bench_gan(warmup, steps, repeats):
    n, h, w = 8, 64, 128
    g = Generator(32, 4, False, True)
    d = MultiScaleD(15, 32, 3)
    opt_g = torch.optim.Adam(g.parameters(), lr=2e-4, betas=(0.5, 0.999))
    opt_d = torch.optim.Adam(d.parameters(), lr=2e-4, betas=(0.5, 0.999))
    labels = torch.randint(0, 12, (n, h, w))
    label = F.one_hot(labels, 12).permute(0, 3, 1, 2).float().contiguous()
    real = torch.rand(n, 3, h, w) * 2 - 1
    real_in = torch.cat([label, real], 1)
    fm_w = (1.0 / 3) * (4.0 / 4) * 10.0

    def step():
        t0 = time.perf_counter()
        fake = g(label)
        pf = d(torch.cat([label, fake.detach()], 1))
        pr = d(real_in)
        loss_d = sum(0.5 * (F.mse_loss(f[-1], torch.zeros_like(f[-1])) + F.mse_loss(r[-1], torch.ones_like(r[-1])))
                     for f, r in zip(pf, pr))
        loss_d.item()
        t1 = time.perf_counter()
        opt_d.zero_grad(set_to_none=True)
        loss_d.backward()
        t2 = time.perf_counter()
        opt_d.step()
        t3 = time.perf_counter()
        pf = d(torch.cat([label, fake], 1))
        loss_g = 0
        for fs, rs in zip(pf, pr):
            loss_g = loss_g + F.mse_loss(fs[-1], torch.ones_like(fs[-1]))
            for a, b in zip(fs[:-1], rs[:-1]):
                loss_g = loss_g + F.l1_loss(a, b.detach()) * fm_w
        loss_g.item()
        t4 = time.perf_counter()
        opt_g.zero_grad(set_to_none=True)
        loss_g.backward()
        t5 = time.perf_counter()
        opt_g.step()
        t6 = time.perf_counter()
        return (t1 - t0) + (t4 - t3), (t2 - t1) + (t5 - t4), (t3 - t2) + (t6 - t5)

    both = nn.ModuleList([g, d])
    fwd_flops = count_conv_flops(both, step)
    run_loop("gen_d", step, fwd_flops, warmup, steps, repeats)


def cpu_seconds():
    """User + system CPU seconds of this process, all threads (getrusage): reported per step
    next to wall time, since under load a 1-thread run's CPU time barely moves."""
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime


def run_loop(name, step, fwd_flops, warmup, steps, repeats):
    t = time.perf_counter()
    for _ in range(warmup):
        step()
    print(f"[{name}] warmup {warmup} steps: {time.perf_counter() - t:.2f}s", file=sys.stderr)
    rates, tf, tb, to, cpu_ms = [], [], [], [], []
    for r in range(repeats):
        sf = sb = so = 0.0
        c = cpu_seconds()
        t = time.perf_counter()
        for _ in range(steps):
            f, b, o = step()
            sf += f; sb += b; so += o
        dt = time.perf_counter() - t
        cpu_ms.append((cpu_seconds() - c) / steps * 1e3)
        rates.append(steps / dt)
        tf.append(sf / steps * 1e3); tb.append(sb / steps * 1e3); to.append(so / steps * 1e3)
        print(f"[{name}] repeat {r}: {steps} steps in {dt:.3f}s = {steps / dt:.3f} steps/s", file=sys.stderr)
    sps = statistics.median(rates)
    step_flops = 3 * fwd_flops
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"RESULT framework=torch-{torch.__version__} net={name} threads={torch.get_num_threads()} "
          f"steps_per_s={sps:.3f} ms_per_step={1e3 / sps:.1f} cpu_ms_per_step={statistics.median(cpu_ms):.1f} fwd_ms={statistics.median(tf):.1f} "
          f"bwd_ms={statistics.median(tb):.1f} opt_ms={statistics.median(to):.1f} "
          f"fwd_gflop={fwd_flops / 1e9:.3f} step_gflop={step_flops / 1e9:.3f} gflops={step_flops * sps / 1e9:.2f} "
          f"peak_rss_mib={rss:.0f} repeats={[round(r, 3) for r in rates]}")


def bench(name, model, x, target, loss_fn, fwd_flops, warmup, steps, repeats):
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)  # weight_decay=0.01 default (same as candle)

    def step():
        t0 = time.perf_counter()
        y = model(x)
        loss = loss_fn(y, target)
        loss.item()
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        return t1 - t0, t2 - t1, t3 - t2

    t = time.perf_counter()
    for _ in range(warmup):
        step()
    print(f"[{name}] warmup {warmup} steps: {time.perf_counter() - t:.2f}s", file=sys.stderr)
    rates, tf, tb, to, cpu_ms = [], [], [], [], []
    for r in range(repeats):
        sf = sb = so = 0.0
        c = cpu_seconds()
        t = time.perf_counter()
        for _ in range(steps):
            f, b, o = step()
            sf += f; sb += b; so += o
        dt = time.perf_counter() - t
        cpu_ms.append((cpu_seconds() - c) / steps * 1e3)
        rates.append(steps / dt)
        tf.append(sf / steps * 1e3); tb.append(sb / steps * 1e3); to.append(so / steps * 1e3)
        print(f"[{name}] repeat {r}: {steps} steps in {dt:.3f}s = {steps / dt:.3f} steps/s", file=sys.stderr)
    sps = statistics.median(rates)
    step_flops = 3 * fwd_flops
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"RESULT framework=torch-{torch.__version__} net={name} threads={torch.get_num_threads()} "
          f"steps_per_s={sps:.3f} ms_per_step={1e3 / sps:.1f} cpu_ms_per_step={statistics.median(cpu_ms):.1f} fwd_ms={statistics.median(tf):.1f} "
          f"bwd_ms={statistics.median(tb):.1f} opt_ms={statistics.median(to):.1f} "
          f"fwd_gflop={fwd_flops / 1e9:.3f} step_gflop={step_flops / 1e9:.3f} gflops={step_flops * sps / 1e9:.2f} "
          f"peak_rss_mib={rss:.0f} repeats={[round(r, 3) for r in rates]}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("net", choices=["gen", "pilot", "gen_d"])
    p.add_argument("--steps", type=int)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--warmup", type=int)
    p.add_argument("--up", default="convt")
    p.add_argument("--norm", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.net == "gen":
        n, h, w = 8, 64, 128
        up_nearest = a.up == "nearest"
        model = Generator(32, 4, up_nearest, a.norm == 1)
        print("generator params:", sum(p.numel() for p in model.parameters()), file=sys.stderr)
        labels = torch.randint(0, 12, (n, h, w))
        x = F.one_hot(labels, 12).permute(0, 3, 1, 2).float().contiguous()
        target = torch.rand(n, 3, h, w) * 2 - 1
        name = f"gen_{'nearest' if up_nearest else 'convt'}{'' if a.norm == 1 else '_nonorm'}"
        bench(name, model, x, target, F.l1_loss, gen_fwd_flops(n, h, w, 32, 4, up_nearest),
              a.warmup if a.warmup is not None else 3, a.steps or 10, a.repeats)
    elif a.net == "gen_d":
        bench_gan(a.warmup if a.warmup is not None else 2, a.steps or 5, a.repeats)
    else:
        n = 32
        model = PilotNet()
        print("pilotnet params:", sum(p.numel() for p in model.parameters()), file=sys.stderr)
        x = torch.rand(n, 3, 64, 128)
        target = torch.rand(n, 1) * 2 - 1
        bench("pilotnet", model, x, target, F.mse_loss, pilot_fwd_flops(n),
              a.warmup if a.warmup is not None else 5, a.steps or 50, a.repeats)


if __name__ == "__main__":
    main()

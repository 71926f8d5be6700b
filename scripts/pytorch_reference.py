#!/usr/bin/env python3
"""PyTorch timings on this machine, to compare `iron bench` with the original implementation.

iron's speed targets are ratios to the original PyTorch implementation on the same machine, and
the machines these benchmarks run on change from day to day. The original cannot be run here, so
this script times in PyTorch, with the paper preset's networks, the network work of:

- `mlp`: the workload of `iron bench mlp`: the SDF network (γ6 input, 39 dims; 8 x 256 softplus
  β = 100, weight norm, skip at 4 with the concatenation / √2; 1 + 256 outputs) on 65,536 points,
  forward without gradient, and forward + normals (∇S with `create_graph`) + backward of
  sum(y·cy) + sum(∇S·cg). Compare with the sum of `iron bench mlp`'s normals and backward
  seconds.
- `stage1`: a lower bound of the original's stage-1 iteration (`iron bench stage1 --preset
  paper`), with the network calls of IRON's `models/renderer.py` (NeuS's renderer) on 512 rays:
  the no-gradient SDF queries of the coarse samples (64 per ray) and of the first 3 up-sampling
  rounds (16 per ray each; the last round's samples are not queried); S and the feature at the
  128 inside samples per ray, and ∇S there by `SDFNetwork.gradient`, which runs the network a
  second time; the colour network there; the background network at all 160 depths of each ray
  (`render_core_outside` gets the inside and the background depths); one backward.
- `stage2`: a lower bound of the original's stage-2 iteration on its reference patch (`iron bench
  stage2 --preset paper --width 128 --distance 2.2`, a 128x128 patch with ~2,800 surface
  pixels): the intersection's no-gradient SDF queries in the original's batches (17
  sphere-tracing batches of the rays still marching, sizes measured by iron's tracer, which is
  the same algorithm; all 128 dense samples of each of the 1,060 rays that did not converge in
  one batch, where iron stops at each ray's first sign change; 7 bisection steps of the 494
  bracketed rays; the SDF computes its 257 outputs, as the original's `sdf()` does); then S, f
  and ∇S at the surface points and at 8,192 uniform points (eikonal), the three material networks
  at the surface points, one backward.

The lower bounds leave out everything but the networks (ray sampling, alpha compositing, the edge
walk and the edge rays, the BRDF, the losses, Adam, Python's work between batches), so the
original takes longer than they say. Run each next to the iron benchmark it matches:

    python3 scripts/pytorch_reference.py mlp|stage1|stage2 [--flush-denormal] [--reps N]

For stage 2 the intersection's batches depend on the SDF and the patch: `--queries` replays those
of a benchmark run (every timed iteration, the mean per iteration; the edge rays' intersection
too, which the built-in batches leave out) instead of the reference patch's built-in ones:

    iron bench stage2 --preset paper --width 128 --distance 2.2 --no-compare --json > s2.json
    python3 scripts/pytorch_reference.py stage2 --queries s2.json

`--flush-denormal` sets FTZ/DAZ as iron does (the original does not). PyTorch's best
configuration also keeps freed memory with jemalloc (Debian: `apt-get install libjemalloc2`):

    LD_PRELOAD=/usr/lib/x86_64-linux-gnu/libjemalloc.so.2 \\
    MALLOC_CONF="retain:true,dirty_decay_ms:-1,muzzy_decay_ms:-1" \\
        python3 scripts/pytorch_reference.py stage2 --flush-denormal

Needs `torch` (`pip install torch`; the CPU is enough). Weights are PyTorch's default
initialization: the time does not depend on them.
"""

import argparse
import json
import time

import torch
from torch import nn

# Rays still marching at sphere-tracing steps 0..16 on the reference patch (iron's tracer; the
# first iteration of `iron bench stage2 --preset paper --width 128 --distance 2.2`). `--queries`
# replaces these with the batches a benchmark run recorded.
TRACE_BATCHES = [16380, 16235, 15156, 12594, 9628, 7601, 6022, 4846, 3959, 3261, 2721, 2291,
                 1956, 1676, 1463, 1269, 1135]
UNCONVERGED, DENSE_SAMPLES, BRACKETED, BISECTIONS = 1060, 128, 494, 7
SURFACE, EIKONAL = 2800, 8192
RAYS, COARSE, UP_ROUNDS, UP_SAMPLES, OUTSIDE = 512, 64, 4, 16, 32
INSIDE = COARSE + UP_ROUNDS * UP_SAMPLES


def pe(x: torch.Tensor, freqs: int) -> torch.Tensor:
    """γ_L(x) = [x, sin(2^k x), cos(2^k x)], k < L (docs/method.md §2)."""
    out = [x]
    for k in range(freqs):
        out += [torch.sin(2.0**k * x), torch.cos(2.0**k * x)]
    return torch.cat(out, 1)


class Mlp(nn.Module):
    """Linear layers with a skip. `style`: "idr" (the layer before the skip outputs width - d_in,
    [h, x] / √2: the SDF network), "wide" ([h, x] / √2 with h of full width: IRON's rendering
    networks), "nerf" ([x, h] unscaled), None (no skip)."""

    def __init__(self, d_in, width, hidden, d_out, skip, act, style=None, weight_norm=True):
        super().__init__()
        dims = [d_in] + [width] * hidden + [d_out]
        self.skip, self.hidden, self.act, self.style = skip, hidden, act, style
        self.lins = nn.ModuleList()
        for l in range(hidden + 1):
            n_in, n_out = dims[l], dims[l + 1]
            if style in ("wide", "nerf") and l == skip:
                n_in += d_in
            if style == "idr" and l + 1 == skip:
                n_out -= d_in
            lin = nn.Linear(n_in, n_out)
            self.lins.append(nn.utils.parametrizations.weight_norm(lin) if weight_norm else lin)

    def forward(self, x):
        h = x
        for l, lin in enumerate(self.lins):
            if self.style is not None and l == self.skip:
                h = torch.cat([x, h], 1) if self.style == "nerf" else torch.cat([h, x], 1) / 2**0.5
            h = lin(h)
            if l < self.hidden:
                h = self.act(h)
        return h


def sdf_network() -> Mlp:
    return Mlp(39, 256, 8, 257, 4, nn.Softplus(beta=100), style="idr")


def query(sdf: Mlp, n: int) -> None:
    """S at n points without gradient, through the whole network."""
    with torch.no_grad():
        sdf(pe(torch.rand(n, 3) * 2 - 1, 6))[:, :1]


def sdf_with_normals(sdf: Mlp, n: int):
    x = (torch.rand(n, 3) * 2 - 1).requires_grad_(True)
    y = sdf(pe(x, 6))
    (g,) = torch.autograd.grad(y[:, 0].sum(), x, create_graph=True)
    return x, y, g


def mlp_workload():
    sdf = sdf_network()
    n = 65536
    x = (torch.rand(n, 39) * 2 - 1).requires_grad_(True)
    cy, cg = torch.randn(n, 257), torch.randn(n, 39)

    def forward():
        with torch.no_grad():
            sdf(x)

    def step():
        y = sdf(x)
        (g,) = torch.autograd.grad(y[:, 0].sum(), x, create_graph=True)
        ((y * cy).sum() + (g * cg).sum()).backward()

    return [("forward (no grad)", forward, 1), ("forward + normals + backward", step, 1)]


def stage1_workload():
    sdf = sdf_network()
    colour = Mlp(349, 256, 8, 3, 4, nn.ReLU(), style="wide")
    # NeRF++ background: γ10 of (p/r, 1/r) (84), a trunk of 8 x 256 ReLU layers with the input
    # re-entering the 6th, density and a 256-wide feature from the trunk, then a 128-wide view
    # branch on [feature, γ4(view)] (256 + 27).
    trunk = Mlp(84, 256, 7, 256, 5, nn.ReLU(), style="nerf", weight_norm=False)
    sigma, feature = nn.Linear(256, 1), nn.Linear(256, 256)
    view = Mlp(283, 128, 1, 3, None, nn.ReLU(), weight_norm=False)

    def no_grad():
        query(sdf, RAYS * COARSE)
        for _ in range(UP_ROUNDS - 1):
            query(sdf, RAYS * UP_SAMPLES)

    def differentiable():
        n = RAYS * INSIDE
        x = (torch.rand(n, 3) * 2 - 1).requires_grad_(True)
        # The original's render_core: sdf_network(pts) for S and the feature (pts not yet
        # requiring a gradient), then sdf_network.gradient(pts), which runs the network again
        # for ∇S (create_graph).
        y = sdf(pe(x.detach(), 6))
        (g,) = torch.autograd.grad(sdf(pe(x, 6))[:, 0].sum(), x, create_graph=True)
        d = torch.nn.functional.normalize(torch.randn(n, 3), dim=1)
        rgb = torch.sigmoid(colour(torch.cat([pe(x, 10), pe(d, 4), g, y[:, 1:]], 1)))
        eikonal = ((g.norm(dim=1) - 1) ** 2).mean()
        # render_core_outside runs on all inside and background depths (z_vals_feed).
        nb = RAYS * (INSIDE + OUTSIDE)
        p = torch.rand(nb, 4)
        dv = torch.nn.functional.normalize(torch.randn(nb, 3), dim=1)
        h = torch.relu(trunk(pe(p, 10)))
        bg_rgb = torch.sigmoid(view(torch.cat([feature(h), pe(dv, 4)], 1)))
        bg = bg_rgb * torch.nn.functional.softplus(sigma(h))
        (rgb.mean() + y[:, :1].mean() + bg.mean() + 0.1 * eikonal).backward()

    return [("no-gradient SDF queries", no_grad, 1), ("differentiable part", differentiable, 1)]


def original_batches(tracing, dense_rays, bisection):
    """The no-gradient SDF batches of one intersection as the original evaluates them: its
    sphere-tracing steps, all `DENSE_SAMPLES` samples of every ray that did not converge in one
    batch, its bisection steps."""
    return tracing + [dense_rays * DENSE_SAMPLES] + bisection


def recorded_queries(path: str):
    """The intersection batches of each timed iteration of `iron bench stage2 --json` (saved in
    `path`), as the original would evaluate them: the sphere-tracing steps, all `DENSE_SAMPLES`
    samples of each ray that did not converge in one batch, the bisection steps; for the patch
    rays and the edge rays. Also the mean number of surface points (patch hits)."""
    try:
        with open(path) as f:
            bench = json.load(f)
        preset = bench["preset"]
        surface = round(bench["hit_fraction_mean"] * bench["patch_size"] ** 2)
        iterations = []
        for patch_and_edges in zip(bench["intersect_queries"], bench["edge_ray_queries"]):
            batches = []
            for q in patch_and_edges:
                batches += original_batches(q["tracing"], q["dense_rays"], q["bisection"])
            iterations.append([int(n) for n in batches if n > 0])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise SystemExit(f"{path}: not the output of `iron bench stage2 --json` ({e!r})")
    if preset != "paper":
        raise SystemExit(f"{path}: a `{preset}` run; the replay has the paper preset's networks "
                         f"and {DENSE_SAMPLES} dense samples (use `iron bench stage2 --preset "
                         f"paper`)")
    if not iterations:
        raise SystemExit(f"{path}: no timed iterations with intersection queries")
    return iterations, surface


def stage2_workload(queries=None):
    """`queries`: a file of `iron bench stage2 --json` to replay (else the reference patch's
    batches above); the intersection's time is then the mean over its iterations."""
    if queries is None:
        iterations = [original_batches(TRACE_BATCHES, UNCONVERGED, [BRACKETED] * BISECTIONS)]
        surface = SURFACE
    else:
        iterations, surface = recorded_queries(queries)
        print(f"replaying {len(iterations)} iterations of {queries}: "
              f"{sum(map(sum, iterations)) / len(iterations):.0f} intersection points and "
              f"{surface} surface points per iteration")
    sdf = sdf_network()
    diffuse = Mlp(349, 256, 8, 3, 4, nn.ReLU(), style="wide")
    specular = Mlp(298, 256, 4, 3, None, nn.ReLU())
    roughness = Mlp(298, 256, 4, 1, None, nn.ReLU())

    def intersection():
        for batches in iterations:
            for n in batches:
                query(sdf, n)

    def differentiable():
        x, y, g = sdf_with_normals(sdf, surface + EIKONAL)
        eikonal = ((g.norm(dim=1) - 1) ** 2).mean()
        xs, n, f = x[:surface], g[:surface], y[:surface, 1:]
        n2 = torch.nn.functional.normalize(n, dim=1)
        kd = torch.sigmoid(diffuse(torch.cat([pe(xs, 10), n, pe(n2, 4), f], 1)))
        ks = specular(torch.cat([pe(xs, 6), n, f], 1)).abs()
        rough = roughness(torch.cat([pe(xs, 6), n, f], 1)).abs()
        (kd.mean() + ks.mean() + rough.mean() + 0.1 * eikonal).backward()

    return [("intersection", intersection, len(iterations)),
            ("differentiable part", differentiable, 1)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workload", choices=["mlp", "stage1", "stage2"])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--flush-denormal", action="store_true",
                    help="set FTZ/DAZ (torch.set_flush_denormal), as iron does")
    ap.add_argument("--queries", metavar="BENCH.json",
                    help="stage2: replay the intersection batches and surface points recorded by "
                         "`iron bench stage2 --json > BENCH.json` (mean per iteration)")
    a = ap.parse_args()
    if a.queries and a.workload != "stage2":
        raise SystemExit("--queries applies to the stage2 workload only")
    if a.flush_denormal and not torch.set_flush_denormal(True):
        raise SystemExit("this CPU does not support flushing denormals")
    torch.manual_seed(0)
    workloads = {"mlp": mlp_workload, "stage1": stage1_workload,
                 "stage2": lambda: stage2_workload(a.queries)}
    parts = workloads[a.workload]()
    print(f"{a.workload}: torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"flush denormal {a.flush_denormal}")
    best = [float("inf")] * len(parts)
    for _ in range(max(a.reps, 1)):
        for i, (_, f, per) in enumerate(parts):
            t = time.perf_counter()
            f()
            best[i] = min(best[i], (time.perf_counter() - t) / per)
    for (name, _, _), s in zip(parts, best):
        print(f"{name}: {s:.3f} s")
    if a.workload != "mlp":
        print(f"lower bound of the original's iteration: {sum(best):.3f} s (best of {a.reps} each)")


if __name__ == "__main__":
    main()

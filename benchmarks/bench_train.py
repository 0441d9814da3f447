"""Training speed: iterations per second of the full training step (centre sampling, 700-NN patch
extraction on the device, forward, loss, backward, AdamW) at batch 128 x 700, for d_fused 512 and
1024, fp32 / TF32 / bf16, our kernels beside the pure-PyTorch references in the same run, with the
peak GPU memory. The target on one H100 is the 150-epoch protocol (37 500 iterations) in 30 minutes
for d_fused = 512 and 60 for 1024, i.e. 48 and 96 ms per iteration.

The training set is synthetic (noisy analytic surfaces of 100 000 points, like the suite's clouds):
the step's cost depends on the cloud sizes, not on the shapes.

    python benchmarks/bench_train.py                       # CUDA, the full table
    python benchmarks/bench_train.py --quick --device cpu  # a smoke run on the CPU

`--compile` adds rows for the native step with the model under torch.compile (inductor fuses the
BatchNorm statistics, activations and casts that eager mode runs as separate kernels); the first
step, which compiles, is timed apart.

Two times per row: `ms_per_iter`, the median of single steps each timed from an idle device, and
`back_to_back_ms`, the mean over steps issued one after another with one sync at the end, as
`msecnet train` runs them (the host prepares the next step while the device computes). The
protocol projection uses the second.
"""
import argparse
import json
import math
import os
import sys
import time

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from _timing import backend_variants, time_back_to_back, time_call, variant_label, write_profile  # noqa: E402
from msecnet import ops  # noqa: E402
from msecnet.model import MSECNet  # noqa: E402
from msecnet.training.dataset import EpochSampler, PackedClouds  # noqa: E402
from msecnet.training.trainer import PRECISIONS, check_backend, precision_context, train_step  # noqa: E402

PROTOCOL_STEPS = 37_500
TARGET_MS = {512: 48.0, 1024: 96.0}


def synthetic_clouds(num_clouds, points, device, seed=0):
    """Noisy spheres, tori and wavy sheets with their exact normals."""
    g = torch.Generator().manual_seed(seed)
    names, clouds, normals = [], [], []
    for c in range(num_clouds):
        kind = ("sphere", "torus", "sheet")[c % 3]
        u, v = torch.rand(points, generator=g) * 2 * math.pi, torch.rand(points, generator=g) * 2 * math.pi
        if kind == "sphere":
            n = torch.randn(points, 3, generator=g)
            n = n / n.norm(dim=1, keepdim=True)
            p = n.clone()
        elif kind == "torus":
            n = torch.stack([u.cos() * v.cos(), u.sin() * v.cos(), v.sin()], 1)
            p = torch.stack([u.cos(), u.sin(), torch.zeros_like(u)], 1) + 0.35 * n
        else:
            x, y = u / math.pi - 1, v / math.pi - 1
            z = 0.1 * torch.sin(3 * x) * torch.cos(3 * y)
            n = torch.stack([-0.3 * torch.cos(3 * x) * torch.cos(3 * y), 0.3 * torch.sin(3 * x) * torch.sin(3 * y),
                             torch.ones_like(x)], 1)
            n = n / n.norm(dim=1, keepdim=True)
            p = torch.stack([x, y, z], 1)
        p = p + (torch.rand(p.shape, generator=g) - 0.5) * 0.01 * 2.0
        names.append(f"{kind}{c}")
        clouds.append(p)
        normals.append(n)
    return PackedClouds(names, clouds, normals, device)


def bench_one(data, d_fused, precision, backend, args, device, compiled=False):
    check_backend(backend, device)
    autocast = precision_context(precision, device)
    torch.manual_seed(0)
    model = MSECNet(d_fused=d_fused).to(device).train()
    forward = torch.compile(model) if compiled else model
    label = variant_label(backend, compiled)
    optimizer = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4, fused=device.type == "cuda")
    # one epoch for every call below (profile 4, compile 1, warm-up, timed, back to back, data 1 + iters): a
    # new epoch's draw (a randperm of all the points) inside the back-to-back mean would be a step's cost
    sampler = EpochSampler(data.num_points, args.batch_size * (args.warmup + 3 * args.iters + 6), args.batch_size, seed=0,
                           device=device)

    def patches():
        return data.patches(sampler.next(), args.patch_size)

    def step():
        xyz, gt, _ = patches()
        train_step(forward, optimizer, xyz, gt, autocast)

    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)
    compile_s = None
    try:
        if compiled:
            start = time.perf_counter()
            step()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            compile_s = round(time.perf_counter() - start, 1)
        elif backend == "native":
            write_profile(args.profile, f"training step d_fused={d_fused} {precision}, batch {args.batch_size}",
                          step, device)
        median = time_call(step, device, repeats=args.iters, warmup=args.warmup) * 1e3
        back_to_back = time_back_to_back(step, device, repeats=args.iters) * 1e3
        data_median = time_call(patches, device, repeats=args.iters, warmup=1) * 1e3
    except torch.cuda.OutOfMemoryError:
        return {"d_fused": d_fused, "precision": precision, "backend": label, "error": "out of memory"}
    finally:
        ops.set_backend("native")
    row = {"d_fused": d_fused, "precision": precision, "backend": label, "ms_per_iter": round(median, 2),
           "back_to_back_ms": round(back_to_back, 2),
           "it_per_s": round(1e3 / median, 2), "data_ms": round(data_median, 2)}
    if compile_s is not None:
        row["first_step_s"] = compile_s
    if device.type == "cuda":
        row["peak_mem_gb"] = round(torch.cuda.max_memory_allocated(device) / 2**30, 2)
    if args.batch_size == 128 and args.patch_size == 700:  # the protocol's sizes: project the whole run
        row["protocol_minutes"] = round(PROTOCOL_STEPS * back_to_back / 6e4, 1)
        if d_fused in TARGET_MS:
            row["target_ms"] = TARGET_MS[d_fused]
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--d-fused", type=int, nargs="+", default=[512, 1024])
    p.add_argument("--precision", nargs="+", choices=PRECISIONS, default=list(PRECISIONS))
    p.add_argument("--backend", nargs="+", choices=("native", "reference"), default=["native", "reference"])
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--patch-size", type=int, default=700)
    p.add_argument("--clouds", type=int, default=32, help="training clouds (the suite has 32)")
    p.add_argument("--points", type=int, default=100_000)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--threads", type=int, help="CPU intra-op threads")
    p.add_argument("--json", help="write the results here as well")
    p.add_argument("--profile", metavar="FILE", help="write a kernel-by-kernel profile of the first native config")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    p.add_argument("--compile", action="store_true", help="also time the native step with torch.compile(model)")
    args = p.parse_args(argv)
    if args.quick:
        args.batch_size, args.patch_size, args.clouds, args.points = 4, 128, 2, 3000
        args.warmup, args.iters, args.precision = 1, 3, ["fp32"]
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("bench_train: no GPU visible; pass --device cpu (with --quick for a smoke run)")
    data = synthetic_clouds(args.clouds, args.points, device)
    rows = []
    for d_fused in args.d_fused:
        for precision in args.precision:
            for backend, compiled in backend_variants(args.backend, args.compile):
                try:
                    rows.append(bench_one(data, d_fused, precision, backend, args, device, compiled))
                except RuntimeError as exc:  # no kernels for this device in this build; an inductor failure
                    rows.append({"d_fused": d_fused, "precision": precision,
                                 "backend": variant_label(backend, compiled), "error": str(exc)[-300:]})
                print(json.dumps(rows[-1]), file=sys.stderr)
    by_key = {(r["d_fused"], r["precision"], r["backend"]): r for r in rows}
    for r in rows:
        ref = by_key.get((r["d_fused"], r["precision"], "reference"))
        if r["backend"] == "native" and "ms_per_iter" in r and ref and "ms_per_iter" in ref:
            r["speedup_vs_reference"] = round(ref["ms_per_iter"] / r["ms_per_iter"], 2)
    device_name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"cpu ({torch.get_num_threads()} threads)"
    header = f"{'d_fused':>7} {'precision':>9} {'backend':>14} {'ms/it':>8} {'b2b ms':>8} {'it/s':>7} {'data ms':>8} " \
             f"{'150 ep min':>10} {'target':>7} {'peak GB':>8} {'x ref':>6}"
    print(f"training step, batch {args.batch_size} x {args.patch_size} points, {args.clouds} clouds x {args.points} "
          f"points, {device_name}, torch {torch.__version__}")
    print(header)
    for r in rows:
        if "error" in r:
            print(f"{r['d_fused']:>7} {r['precision']:>9} {r['backend']:>14}  {r['error'][:80]}")
            continue
        print(f"{r['d_fused']:>7} {r['precision']:>9} {r['backend']:>14} {r['ms_per_iter']:>8.2f} {r['back_to_back_ms']:>8.2f} {r['it_per_s']:>7.2f} "
              f"{r['data_ms']:>8.2f} {r.get('protocol_minutes', '-'):>10} {r.get('target_ms', '-'):>7} "
              f"{r.get('peak_mem_gb', '-'):>8} {r.get('speedup_vs_reference', '-'):>6}")
    result = {"device": device_name, "torch": torch.__version__, "batch_size": args.batch_size,
              "patch_size": args.patch_size, "clouds": args.clouds, "points": args.points, "rows": rows}
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()

"""Full-cloud inference speed (msecnet.estimate_normals) and the accuracy cost of each precision.

    python benchmarks/bench_inference.py [--cloud FILE] [--device cuda] [--d-fused 256 512 1024]
        [--precisions fp32 tf32 bf16 fp16] [--backends native reference] [--json results.json]

Speed: one 100 000-point cloud (default the genuine PCPNet test cloud netsuke100k.xyz from
../shared/data/pcpnet/, else a generated torus of --points points), end to end from a numpy array to a
numpy array of unit normals, after warm-up, median of repeats; file reading and writing are timed
separately. A second set of runs with device synchronisation between stages gives the breakdown
(cover / patches / forward / merge). Each configuration runs on our kernels ("native") and on the
pure-PyTorch reference ops in the same process, on the same card.

Accuracy cost: angle RMSE (degrees, unoriented) of each precision's normals against fp32's, on the
evaluation points of the analytic test shapes of the PCPNet-like suite (generated in code, 100 000
points each; not PCPNet), with --weights (default: the best shipped model, else a seeded random one).
"""
import argparse
import inspect
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import backend_variants, time_call, variant_label, write_profile  # noqa: E402

from msecnet import io, ops
from msecnet.inference import PRECISIONS, estimate_normals, graphs, patch_cover
from msecnet.inference.estimate import default_batch_size, normalised
from msecnet.model import MSECNet

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_CANDIDATES = [os.environ.get("MSECNET_SHARED", ""), os.path.join(ROOT, "..", "shared"),
                     os.path.join(ROOT, "shared"), "/work/shared"]
DEFAULT_CLOUD = os.path.join("data", "pcpnet", "netsuke100k.xyz")
STAGES = ("cover", "patches", "forward", "merge")


def default_cloud():
    for base in SHARED_CANDIDATES:
        path = os.path.join(base, DEFAULT_CLOUD) if base else ""
        if path and os.path.isfile(path):
            return os.path.abspath(path)
    return None


def torus(n, seed=0, big=1.0, small=0.35):
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(0, 2 * np.pi, (2, n))
    r = big + small * np.cos(v)
    return np.stack([r * np.cos(u), r * np.sin(u), small * np.sin(v)], 1).astype(np.float32)


def file_io_seconds(path, points, repeats):
    """Median seconds to read the cloud file and to write points + normals as binary PLY."""
    reads, writes = [], []
    normals = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (len(points), 1))
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            if path:
                start = time.perf_counter()
                io.read_point_cloud(path)
                reads.append(time.perf_counter() - start)
            start = time.perf_counter()
            io.write_point_cloud(os.path.join(tmp, f"out{r}.ply"), points, normals)
            writes.append(time.perf_counter() - start)
    return {"read_s": statistics.median(reads) if reads else None, "write_ply_s": statistics.median(writes)}


def backend_works(name, device):
    one = torch.tensor([1], dtype=torch.int32, device=device)
    try:
        with ops.use_backend(name):
            ops.knn(torch.zeros(1, 3, device=device), one, torch.zeros(1, 3, device=device), one, 1)
        return True
    except (RuntimeError, NotImplementedError):
        return False


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_config(points, model, device, precision, batch_size, warmup, repeats, compile=False):
    """(median end-to-end seconds, median seconds per stage, normals of the last run)."""
    run = dict(model=model, device=device, precision=precision, batch_size=batch_size, progress=False,
               compile=compile)
    for _ in range(warmup):
        estimate_normals(points, **run)
    totals = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        normals = estimate_normals(points, **run)
        sync(device)
        totals.append(time.perf_counter() - start)
    stages = {s: [] for s in STAGES}
    for _ in range(repeats):
        timings = {}
        estimate_normals(points, timings=timings, **run)
        for s in STAGES:
            stages[s].append(timings.get(s, 0.0))
    return statistics.median(totals), {s: statistics.median(v) for s, v in stages.items()}, normals


def time_cover(points, device, settings, repeats, end_to_end):
    """Median seconds of `patch_cover` alone and of `end_to_end(cover_candidates)` (a whole
    estimate_normals call) per FIRST:MAX candidate setting, the default's first (the comparison in
    the same run); every setting must give the default's centres."""
    xyz = normalised(points, device)  # the cloud as estimate_normals covers it
    expected = patch_cover(xyz)
    defaults = inspect.signature(patch_cover).parameters
    default = f"{defaults['first_candidates'].default}:{defaults['max_candidates'].default}"
    rows = []
    for setting in dict.fromkeys([default, *settings]):
        first, cap = (int(v) for v in setting.split(":"))

        def cover():
            return patch_cover(xyz, first_candidates=first, max_candidates=cap)
        if not torch.equal(cover(), expected):
            raise AssertionError(f"the cover with candidates {setting} differs from the default's")
        rows.append({"first_candidates": first, "max_candidates": cap, "default": setting == default,
                     "centres": expected.numel(),
                     "cover_s": time_call(cover, device, repeats=repeats, warmup=1),
                     "end_to_end_s": time_call(lambda: end_to_end((first, cap)), device, repeats=repeats, warmup=1)})
        print(f"  cover, candidates {setting}: {rows[-1]['cover_s'] * 1e3:.1f} ms alone, "
              f"{rows[-1]['end_to_end_s'] * 1e3:.1f} ms end to end", file=sys.stderr)
    return rows


def angle_rmse(a, b):
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return float(np.sqrt(np.mean(np.degrees(np.arccos(np.clip(np.abs((a * b).sum(1)), 0, 1))) ** 2)))


def suite_analytic_clouds():
    """The PCPNet-like suite's analytic test clouds, generated exactly as the suite generates them."""
    from msecnet.data import suite
    for shape in suite.TEST_ANALYTIC:
        name = shape + suite.size_tag(suite.N_POINTS)
        points, _, pidx = suite.make_cloud(suite.analytic_source(shape), "", suite.N_POINTS, suite.N_EVAL,
                                           suite.cloud_seed(name))
        yield name, points, pidx


def precision_costs(model, device, precisions, batch_size):
    """{precision: mean over the suite's analytic test clouds of the angle RMSE against fp32}."""
    per_cloud = {p: [] for p in precisions if p != "fp32"}
    for name, points, pidx in suite_analytic_clouds():
        reference = estimate_normals(points, model=model, device=device, precision="fp32", batch_size=batch_size)
        for p in per_cloud:
            normals = estimate_normals(points, model=model, device=device, precision=p, batch_size=batch_size)
            per_cloud[p].append(angle_rmse(normals[pidx], reference[pidx]))
        print(f"  accuracy: {name} done", file=sys.stderr)
    return {p: float(np.mean(v)) for p, v in per_cloud.items()}


def load_accuracy_model(weights, d_fused, device):
    from msecnet.pretrained import available, load_pretrained, load_weights
    if weights and os.path.isfile(weights):
        return load_weights(weights, device=device), weights
    if weights or available():
        return load_pretrained(weights, device=device), weights or "best shipped"
    torch.manual_seed(0)
    return MSECNet(d_fused=d_fused).eval().to(device), f"random (seed 0, d_fused={d_fused}; no shipped weights)"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cloud", default=None, help="cloud file to time (default: netsuke100k.xyz, else a torus)")
    parser.add_argument("--points", type=int, default=None,
                        help="time a generated torus of this many points instead of the cloud file")
    parser.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    parser.add_argument("--d-fused", type=int, nargs="+", default=[256, 512, 1024])
    parser.add_argument("--precisions", nargs="+", choices=sorted(PRECISIONS), default=None,
                        help="default: all four on CUDA, fp32 on the CPU")
    parser.add_argument("--backends", nargs="+", choices=("native", "reference"), default=["native", "reference"])
    parser.add_argument("--batch-size", type=int, default=None, help="default: estimate_normals' (128 on CUDA, 16 on the CPU)")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--reference-repeats", type=int, default=3, help="repeats on the (slow) reference ops")
    parser.add_argument("--weights", default=None, help="model for the accuracy cost (file or shipped name)")
    parser.add_argument("--accuracy-d-fused", type=int, default=1024, help="random model width when no weights ship")
    parser.add_argument("--no-accuracy", action="store_true", help="skip the accuracy cost of the precisions")
    parser.add_argument("--compile", action="store_true",
                        help="also time our backend with the network under torch.compile (compilation is warm-up)")
    parser.add_argument("--json", default=os.path.join(ROOT, "benchmarks", "results", "bench_inference.json"))
    parser.add_argument("--profile", metavar="FILE", help="write a kernel-by-kernel profile of the first native run")
    parser.add_argument("--trace", metavar="FILE", help="with --profile: a Chrome trace of the profiled calls too")
    parser.add_argument("--cover-candidates", nargs="+", metavar="FIRST:MAX", default=[],
                        help="also time the patch cover alone and end to end (last --d-fused, first precision) "
                             "with these candidate counts, and with patch_cover's defaults")
    args = parser.parse_args(argv)

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    precisions = args.precisions or (sorted(PRECISIONS) if device.type == "cuda" else ["fp32"])
    path = None if args.points else args.cloud or default_cloud()
    if path:
        points, _ = io.read_point_cloud(path)
        source = os.path.basename(path)
    else:
        n = args.points or 100_000
        points, source = torus(n), "generated torus"
    backends = [b for b in args.backends if backend_works(b, device)]
    skipped = sorted(set(args.backends) - set(backends))
    card = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    print(f"cloud: {source} ({len(points)} points); device: {card}; backends: {backends}"
          + (f" (no kernels for {skipped} in this build)" if skipped else ""), file=sys.stderr)

    args.batch_size = args.batch_size or default_batch_size(device)
    results = {"cloud": source, "points": len(points), "device": card, "batch_size": args.batch_size,
               "torch": torch.__version__, "skipped_backends": skipped,
               "file_io": file_io_seconds(path, points, max(1, args.repeats)), "runs": []}
    for d in args.d_fused:
        torch.manual_seed(0)
        model = MSECNet(d_fused=d).eval().to(device)  # speed does not depend on the weights
        for precision in precisions:
            for backend, compiled in backend_variants(backends, args.compile):
                label = variant_label(backend, compiled)
                repeats = args.repeats if backend == "native" else args.reference_repeats
                if device.type == "cuda":  # each row's peak counts its own CUDA graph, not an earlier row's
                    graphs.clear_cache()
                    torch.cuda.empty_cache()
                    torch.cuda.reset_peak_memory_stats(device)
                if backend == "native" and not compiled:
                    write_profile(args.profile, f"estimate_normals d_fused={d} {precision}, {len(points)} points",
                                  lambda: estimate_normals(points, model=model, device=device, precision=precision,
                                                           progress=False, batch_size=args.batch_size), device,
                                  trace=args.trace)
                warmup = max(min(args.warmup, repeats), 1 if compiled else 0)  # compiling is warm-up
                with ops.use_backend(backend):
                    total, stages, _ = time_config(points, model, device, precision, args.batch_size, warmup,
                                                   repeats, compile=compiled)
                results["runs"].append({"d_fused": d, "precision": precision, "backend": label,
                                        "end_to_end_s": total, **{s + "_s": v for s, v in stages.items()}})
                if device.type == "cuda":  # reserved: a graph's activations live in its private pool
                    results["runs"][-1]["peak_gpu_gb"] = round(torch.cuda.max_memory_reserved(device) / 2**30, 2)
                print(f"  d_fused={d} {precision} {label}: {total * 1e3:.1f} ms", file=sys.stderr)
    if args.cover_candidates:  # end to end with the last width and the first precision timed above
        results["cover"] = time_cover(points, device, args.cover_candidates, args.repeats, lambda counts: estimate_normals(
            points, model=model, device=device, precision=precisions[0], progress=False, batch_size=args.batch_size,
            cover_candidates=counts))
        results["cover_end_to_end_config"] = {"d_fused": args.d_fused[-1], "precision": precisions[0]}
    if not args.no_accuracy and set(precisions) - {"fp32"}:  # fp32 is the reference, timed or not
        model, label = load_accuracy_model(args.weights, args.accuracy_d_fused, device)
        with ops.use_backend(backends[0]):
            results["accuracy"] = {"model": label, "data": "PCPNet-like suite, analytic test shapes (not PCPNet)",
                                   "rmse_vs_fp32_deg": precision_costs(model, device, precisions, args.batch_size)}

    print_table(results)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=2)
    print(f"results written to {args.json}", file=sys.stderr)


def print_table(results):
    reference = {(r["d_fused"], r["precision"]): r["end_to_end_s"]
                 for r in results["runs"] if r["backend"] == "reference"}
    print(f"\n{results['cloud']}, {results['points']} points, {results['device']}, batch {results['batch_size']}")
    io_times = results["file_io"]
    read = f"{io_times['read_s'] * 1e3:.1f} ms" if io_times["read_s"] is not None else "n/a (generated)"
    print(f"file I/O (not in end to end): read {read}, write binary PLY {io_times['write_ply_s'] * 1e3:.1f} ms\n")
    print("| d_fused | precision | backend | end to end ms | cover | patches | forward | merge | reference/ours |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results["runs"]:
        ref = reference.get((r["d_fused"], r["precision"]))
        ratio = f"{ref / r['end_to_end_s']:.1f}x" if ref and r["backend"].startswith("native") else ""
        stages = " | ".join(f"{r[s + '_s'] * 1e3:.1f}" for s in STAGES)
        print(f"| {r['d_fused']} | {r['precision']} | {r['backend']} | {r['end_to_end_s'] * 1e3:.1f} | {stages} "
              f"| {ratio} |")
    for row in results.get("cover", []):
        print(f"cover candidates {row['first_candidates']}:{row['max_candidates']}: alone {row['cover_s'] * 1e3:.1f} ms "
              f"({row['centres']} centres), end to end {row['end_to_end_s'] * 1e3:.1f} ms"
              f"{' (default)' if row['default'] else ''}")
    if "accuracy" in results:
        acc = results["accuracy"]
        print(f"\naccuracy cost, angle RMSE vs fp32 (deg), {acc['data']}, model {acc['model']}:")
        for p, v in acc["rmse_vs_fp32_deg"].items():
            print(f"  {p}: {v:.4f}")


if __name__ == "__main__":
    main()

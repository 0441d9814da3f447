"""Where one profiled estimate_normals call spends its time, from the Chrome trace that
`bench_inference.py --profile FILE --trace TRACE` writes (plain or gzipped JSON).

It takes one of the profiled calls (default: the last; a call starts at its first
"msecnet.stage.cover" range) and prints
  - the GPU's busy time (the union of kernels over all streams) against the call's span,
  - per stage range: host milliseconds, top-level ops, kernel launches and host syncs,
  - the GPU's busy share per millisecond window with the largest kernels in it (the gaps are where
    the GPU waited for the host),
  - the kernels by total time.
Usage: python benchmarks/trace_report.py TRACE [--call -1] [--top 25] [--passes-per-call 4]
"""
import argparse
import collections
import gzip
import json

STAGE = "msecnet.stage."
LAUNCHES = ("cudaLaunchKernel", "cuLaunchKernel", "cuLaunchKernelEx", "cudaGraphLaunch")


def load(path):
    opener = gzip.open if path.endswith(".gz") else open
    with opener(path, "rt") as f:
        return json.load(f)["traceEvents"]


def union_ms(intervals):
    """Total length of the union of (start, end) microsecond intervals, in ms."""
    total, current = 0.0, None
    for start, end in sorted(intervals):
        if current is None or start > current[1]:
            if current is not None:
                total += current[1] - current[0]
            current = [start, end]
        else:
            current[1] = max(current[1], end)
    return (total + (current[1] - current[0] if current else 0.0)) / 1e3


def split_calls(events, passes_per_call):
    """Start times (host clock) of the profiled calls: every passes_per_call-th cover range (a call
    enters the cover stage once per pass, plus once for the pass that finds the cover complete)."""
    covers = sorted(e["ts"] for e in events if e.get("cat") == "user_annotation" and e["name"] == STAGE + "cover")
    return covers[::passes_per_call]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("trace")
    parser.add_argument("--call", type=int, default=-1, help="which profiled call (Python index)")
    parser.add_argument("--top", type=int, default=25, help="kernels to list")
    parser.add_argument("--passes-per-call", type=int, default=4,
                        help="cover ranges per call: the cover's passes + 1 (3 + 1 for 100 000 points)")
    args = parser.parse_args(argv)
    events = load(args.trace)
    starts = split_calls(events, args.passes_per_call)
    start = starts[args.call]
    end = starts[starts.index(start) + 1] if start != starts[-1] else float("inf")
    launch_time = {e["args"]["correlation"]: e["ts"] for e in events
                   if e.get("cat") == "cuda_runtime" and "correlation" in e.get("args", {})}
    kernels = sorted((e for e in events if e.get("cat") == "kernel"
                      and start <= launch_time.get(e["args"].get("correlation"), -1) < end), key=lambda e: e["ts"])
    if not kernels:
        raise SystemExit("no kernels launched in that call: is this a CUDA trace of estimate_normals?")
    gpu0, gpu1 = kernels[0]["ts"], max(e["ts"] + e["dur"] for e in kernels)
    busy = union_ms((e["ts"], e["ts"] + e["dur"]) for e in kernels)
    print(f"call {args.call} of {len(starts)}: {len(kernels)} kernels, first to last {(gpu1 - gpu0) / 1e3:.2f} ms, "
          f"GPU busy {busy:.2f} ms, kernel sum {sum(e['dur'] for e in kernels) / 1e3:.2f} ms")

    print("\nstage ranges (host):  start ms  host ms  top-level ops  launches  syncs")
    runtime = [e for e in events if e.get("cat") == "cuda_runtime" and start <= e["ts"] < end]
    ops = sorted((e for e in events if e.get("cat") == "cpu_op" and start <= e["ts"] < end),
                 key=lambda e: (e["ts"], -e["dur"]))
    ranges = sorted((e for e in events if e.get("cat") == "user_annotation" and e["name"].startswith(STAGE)
                     and start <= e["ts"] < end), key=lambda e: e["ts"])
    for r in ranges:
        lo, hi = r["ts"], r["ts"] + r["dur"]
        top, covered_to = 0, -1.0
        for e in ops:
            if lo <= e["ts"] < hi and e["ts"] >= covered_to:
                top, covered_to = top + 1, e["ts"] + e["dur"]
        inside = collections.Counter(e["name"] for e in runtime if lo <= e["ts"] < hi)
        print(f"  {r['name'][len(STAGE):]:9s} {(lo - start) / 1e3:8.2f} {r['dur'] / 1e3:8.2f} {top:14d} "
              f"{sum(inside[n] for n in LAUNCHES):9d} {inside['cudaStreamSynchronize']:6d}")

    print("\nGPU busy per ms (from the call's first kernel): share, largest kernels")
    windows = int((gpu1 - gpu0) // 1000) + 1
    share = [0.0] * windows
    names = [collections.Counter() for _ in range(windows)]
    for e in kernels:
        s, f = e["ts"] - gpu0, e["ts"] - gpu0 + e["dur"]
        for w in range(int(s // 1000), min(windows, int(f // 1000) + 1)):
            overlap = min(f, (w + 1) * 1000) - max(s, w * 1000)
            if overlap > 0:
                share[w] += overlap
                names[w][e["name"][:40]] += overlap
    for w in range(windows):  # above 100 %: streams overlapping
        shown = ", ".join(f"{n} {v / 1e3:.2f}" for n, v in names[w].most_common(2))
        print(f"  {w:3d} {share[w] / 10:5.0f} %  {shown}")

    print(f"\nkernels by total time (top {args.top}): ms  count  name")
    totals = collections.defaultdict(lambda: [0.0, 0])
    for e in kernels:
        totals[e["name"][:110]][0] += e["dur"] / 1e3
        totals[e["name"][:110]][1] += 1
    for name, (ms, count) in sorted(totals.items(), key=lambda item: -item[1][0])[:args.top]:
        print(f"  {ms:7.3f} {count:5d}  {name}")


if __name__ == "__main__":
    main()

"""Shared timing helper for the benchmarks: warm-up, then the median of repeats; on CUDA the time
between two events on the current stream (synchronised before reading), on the CPU wall time."""
import os
import statistics
import time

import torch


def variant_label(backend, compiled):
    """A benchmark row's backend name: "native", "reference", or "native+compile"."""
    return backend + ("+compile" if compiled else "")


def backend_variants(backends, compile):
    """(backend, compiled) per row: each backend as it is, then ours under torch.compile when asked."""
    return [(b, False) for b in backends] + ([("native", True)] if compile and "native" in backends else [])


def time_back_to_back(fn, device="cpu", repeats=5):
    """Mean seconds of `fn()` over `repeats` calls issued back to back with one sync at the end, the
    way a training loop runs them: the host queues the next call while the device works (which
    `time_call`, timing each call from an idle device, leaves out)."""
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    sync()
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    sync()
    return (time.perf_counter() - start) / repeats


def time_call(fn, device="cpu", repeats=5, warmup=1, budget_s=None):
    """Median seconds of `fn()` over `repeats` runs after `warmup` runs. With `budget_s`, stops
    repeating once that much time has been spent (at least one timed run)."""
    cuda = torch.device(device).type == "cuda"
    for _ in range(warmup):
        fn()
    if cuda:
        torch.cuda.synchronize()
    times, spent = [], 0.0
    for _ in range(repeats):
        if cuda:
            begin, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            begin.record()
            fn()
            end.record()
            end.synchronize()
            t = begin.elapsed_time(end) / 1000.0
        else:
            t0 = time.perf_counter()
            fn()
            t = time.perf_counter() - t0
        times.append(t)
        spent += t
        if budget_s is not None and spent >= budget_s:
            break
    return statistics.median(times)


def write_profile(path, title, fn, device="cpu", trace=None):
    """`profile_table` of `fn` into `path` under `title`, once: a run that profiles its first
    configuration leaves later ones alone. `trace`: also a Chrome trace of those calls there (the
    timeline: gaps between kernels, overlap of the streams)."""
    if not path or os.path.exists(path):
        return
    with open(path, "w") as f:
        f.write(f"{title}\n{profile_table(fn, device, trace=trace)}")


def profile_table(fn, device="cpu", steps=3, row_limit=30, trace=None):
    """torch.profiler table of `steps` calls of `fn` (after one warm-up), by self time on the device:
    where the time of a benchmarked configuration goes, kernel by kernel."""
    from torch.profiler import ProfilerActivity, profile
    cuda = torch.device(device).type == "cuda"
    fn()
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])
    with profile(activities=activities) as prof:
        for _ in range(steps):
            fn()
        if cuda:
            torch.cuda.synchronize()
    if trace:
        prof.export_chrome_trace(trace)
    sort_by = "self_cuda_time_total" if cuda else "self_cpu_time_total"
    averages = prof.key_averages()
    table = averages.table(sort_by=sort_by, row_limit=row_limit, max_name_column_width=70)
    # The ranges estimate_normals marks per stage: host time against the device time of their kernels
    # (the CPU-side entry of each range; the profiler also lists its span on the GPU apart).
    from msecnet.inference.estimate import STAGE_PREFIX
    from torch.autograd import DeviceType
    stages = [f"{e.key}: host {e.cpu_time_total / 1e3 / steps:.2f} ms, kernels {e.device_time_total / 1e3 / steps:.2f} ms "
              f"per call" for e in averages if e.key.startswith(STAGE_PREFIX) and e.device_type == DeviceType.CPU]
    return f"{steps} calls\n" + table + "".join(f"\n{line}" for line in stages)

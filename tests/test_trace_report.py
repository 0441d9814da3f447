"""benchmarks/trace_report.py on a small made-up trace: two calls, two streams, one host sync."""
import gzip
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import trace_report  # noqa: E402


def _trace(path):
    events, correlation = [], 0

    def kernel(host_ts, gpu_ts, dur, name, stream=7):
        nonlocal correlation
        correlation += 1
        events.append({"cat": "cuda_runtime", "name": "cudaLaunchKernel", "ts": host_ts, "dur": 5,
                       "args": {"correlation": correlation}})
        events.append({"cat": "kernel", "name": name, "ts": gpu_ts, "dur": dur, "tid": stream,
                       "args": {"correlation": correlation}})

    for call, base in enumerate((0, 100_000)):
        for p in range(2):  # passes per call: one real, one that finds the cover complete
            events.append({"cat": "user_annotation", "name": "msecnet.stage.cover", "ts": base + 10 * p, "dur": 8})
        events.append({"cat": "user_annotation", "name": "msecnet.stage.forward", "ts": base + 30, "dur": 50})
        events.append({"cat": "cpu_op", "name": "aten::mm", "ts": base + 31, "dur": 10})
        events.append({"cat": "cpu_op", "name": "aten::mm_inner", "ts": base + 32, "dur": 2})  # nested: not top-level
        events.append({"cat": "cuda_runtime", "name": "cudaStreamSynchronize", "ts": base + 45, "dur": 1})
        kernel(base + 1, base + 1000, 1000, "cover_kernel", stream=9)
        kernel(base + 33, base + 1500, 2000, "gemm")  # overlaps the cover kernel on another stream
        kernel(base + 40, base + 5000, 500 + call * 500, "gemm")  # after a 1.5 ms gap
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_the_report_splits_calls_and_measures_busy_time(tmp_path, capsys):
    path = str(tmp_path / "trace.json.gz")
    _trace(path)
    trace_report.main([path, "--passes-per-call", "2"])
    out = capsys.readouterr().out
    # the last call: kernels from 1.0 to 6.0 ms, busy 1.0-3.5 (union of two streams) + 5.0-6.0 ms
    assert "call -1 of 2: 3 kernels, first to last 5.00 ms, GPU busy 3.50 ms, kernel sum 4.00 ms" in out
    forward = next(line for line in out.splitlines() if line.strip().startswith("forward"))
    host_ms, top, launches, syncs = forward.split()[2:]  # the nested op is not counted again
    assert (host_ms, top, launches, syncs) == ("0.05", "1", "2", "1")
    assert [line.split() for line in out.splitlines()[-2:]] == [["3.000", "2", "gemm"], ["1.000", "1", "cover_kernel"]]
    trace_report.main([path, "--passes-per-call", "2", "--call", "0"])
    assert "GPU busy 3.00 ms" in capsys.readouterr().out  # the first call's last kernel is 0.5 ms shorter

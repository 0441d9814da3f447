"""Time every msecnet point op at the model's shapes and on one large cloud: ours (compiled kernels)
vs the pure-PyTorch reference vs the best installed peer library, side by side in one run.

    python benchmarks/bench_ops.py --device cpu --json ops_cpu.json [--quick]

Ops whose kernel is not registered in this build show "n/a". References that would take minutes are
run on a slice and extrapolated linearly (the row says so). Peers are optional imports: fpsample,
pykdtree, scipy cKDTree, Open3D (CPU); torch-cluster, PyTorch3D (CUDA). A peer is timed only once its
picks match ours (the row names a peer that differs or fails).
"""
import argparse
import json
import os
import platform
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import time_call  # noqa: E402

from msecnet import ops  # noqa: E402
from msecnet.ops import _checks  # noqa: E402
from msecnet.training.checkpoint import git_commit  # noqa: E402

B, N = 128, 700


HOST_OPS = ("cover_replay",)  # steps of the GPU pipeline that run on the host: their CPU kernel


def registered(op, device):
    key = "CUDA" if torch.device(device).type == "cuda" and op not in HOST_OPS else "CPU"
    try:
        return torch._C._dispatch_has_kernel_for_dispatch_key("msecnet::" + op, key)
    except RuntimeError:
        return False


def peer_fns(device):
    """name -> {task: (fn(args), picks(out, args))} for the peers importable here: picks gives the
    indices (FPS samples, kNN neighbours; local to each cloud) that the row checks before timing fn."""
    peers = {}
    stacked = lambda out, *args: np.stack(out)
    result = lambda out, *args: out
    if device.type == "cpu":
        try:
            import fpsample
            peers["fpsample"] = {
                "fps_batch": (lambda p, m: [fpsample.bucket_fps_kdline_sampling(c, m, 3, start_idx=0) for c in p],
                              stacked),
                "fps_cloud": (lambda p, m: fpsample.bucket_fps_kdline_sampling(p, m, 7, start_idx=0), result)}
        except ImportError:
            pass
        try:
            from pykdtree.kdtree import KDTree
            peers["pykdtree"] = {"knn": (lambda ref, q, k: KDTree(ref).query(q, k=k), lambda out, *args: out[1])}
        except ImportError:
            pass
        try:
            from scipy.spatial import cKDTree
            peers["scipy cKDTree"] = {"knn": (lambda ref, q, k: cKDTree(ref).query(q, k=k, workers=-1),
                                              lambda out, *args: out[1])}
        except ImportError:
            pass
        try:
            import open3d as o3d
            pcd = lambda a: o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a.astype(np.float64)))
            peers["Open3D"] = {"fps_cloud": (lambda p, m: pcd(p).farthest_point_down_sample(m), _rows_of_points)}
        except ImportError:
            pass
    else:
        try:
            import torch_cluster
            # flat indices over the batch, the neighbours' (row 1 of the assignment) grouped by query
            local = lambda flat, count, size: flat.view(count, -1) - torch.arange(count, device=flat.device)[:, None] * size
            peers["torch-cluster"] = {
                "fps_batch_t": (lambda p, m: torch_cluster.fps(
                    p.reshape(-1, 3), torch.arange(p.shape[0], device=p.device).repeat_interleave(p.shape[1]),
                    m / p.shape[1], random_start=False), lambda out, p, m: local(out, p.shape[0], p.shape[1])),
                "knn_t": (lambda ref, q, k: torch_cluster.knn(ref.reshape(-1, 3), q.reshape(-1, 3), k,
                                                              torch.arange(ref.shape[0], device=ref.device).repeat_interleave(ref.shape[1]),
                                                              torch.arange(q.shape[0], device=q.device).repeat_interleave(q.shape[1])),
                          lambda out, ref, q, k: local(out[1], q.shape[0], ref.shape[1]).view(*q.shape[:2], k))}
        except ImportError:
            pass
        try:
            from pytorch3d.ops import knn_points, sample_farthest_points
            peers["PyTorch3D"] = {"fps_batch_t": (lambda p, m: sample_farthest_points(p, K=m), lambda out, *args: out[1]),
                                  "knn_t": (lambda ref, q, k: knn_points(q, ref, K=k), lambda out, *args: out.idx)}
        except ImportError:
            pass
    return peers


def _rows_of_points(out, p, m):
    """The rows of `p` that Open3D's sampled cloud holds (it returns points, not indices)."""
    where = {row.tobytes(): i for i, row in enumerate(p.astype(np.float64))}
    return np.array([where[row.tobytes()] for row in np.asarray(out.points)])


AGREEMENT = 0.999  # share of ours' picks a peer must give to be timed: a near-tie may swap one


def agreement(ours, peer):
    """Share of ours' picks (B, m) that the peer's picks hold in the same row, as sets (a near-tie may
    order them apart)."""
    ours = np.asarray(ours, dtype=np.int64).reshape(-1, ours.shape[-1])
    peer = np.asarray(peer, dtype=np.int64).reshape(-1, np.shape(peer)[-1])
    if ours.shape != peer.shape:
        return 0.0
    keys = lambda a: (a + np.arange(len(a))[:, None] * (max(ours.max(), peer.max()) + 1)).ravel()
    return len(np.intersect1d(keys(ours), keys(peer))) / ours.size


class Bench:
    def __init__(self, device, quick):
        self.device, self.quick = device, quick
        self.repeats = 3 if quick else 7
        self.rows = []
        self.peers = peer_fns(device)

    def time(self, fn, scale=1.0, warmup=1):
        budget = 1.0 if self.quick else 5.0
        return time_call(fn, self.device, repeats=self.repeats, warmup=warmup, budget_s=budget) * scale

    def row(self, name, op, ours, reference, ref_note="", peer_task=None, peer_args=(), expected=None):
        """ours/reference: callables (reference may be (fn, scale) when run on a slice). expected(picks):
        our indices that a peer's picks must match before the peer is timed."""
        entry = {"name": name, "ours_s": None, "reference_s": None, "reference_note": ref_note,
                 "peer": None, "peer_s": None}
        try:
            if registered(op, self.device):
                entry["ours_s"] = self.time(ours)
        except Exception as exc:  # a kernel still being written must not stop the other rows
            entry["ours_error"] = str(exc).splitlines()[0][:120]
        fn, scale = reference if isinstance(reference, tuple) else (reference, 1.0)
        with ops.use_backend("reference"):
            entry["reference_s"] = self.time(fn, scale)
        for peer, tasks in self.peers.items():
            if peer_task in tasks and entry["ours_s"] is not None:  # nothing of ours to check it against
                run, picks = tasks[peer_task]
                try:  # the check's run is the peer's warm-up
                    got = _numpy(picks(run(*peer_args), *peer_args))
                    share = agreement(_numpy(expected(got)), got)
                except Exception as exc:  # e.g. torch-cluster's CUDA kNN takes k <= 100 only
                    entry.setdefault("peers_not_timed", {})[peer] = str(exc).splitlines()[0][:120]
                    continue
                if share < AGREEMENT:
                    entry.setdefault("peers_not_timed", {})[peer] = f"differs from ours: {share:.1%} of the picks shared"
                    continue
                t = self.time(lambda: run(*peer_args), warmup=0)
                if entry["peer_s"] is None or t < entry["peer_s"]:
                    entry["peer"], entry["peer_s"] = peer, t
        self.rows.append(entry)
        print(format_row(entry), flush=True)


def _numpy(x):
    return x.cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def fps_from(points, picks):
    """Our FPS of each cloud of `points` (B, N, 3) from the peer's first pick in it: a peer may start
    elsewhere than asked (fpsample 1.0.2's bucket samplers do), an FPS of the same cost."""
    picks = picks.reshape(len(points), -1)
    return torch.cat([ops.fps_dense(c[None], picks.shape[1], start=int(s)) for c, s in zip(points, picks[:, 0])])


def fmt_t(t):
    return "n/a" if t is None else (f"{t * 1e3:9.2f} ms" if t < 10 else f"{t:9.1f} s ")


def fmt_ratio(a, b):
    return "" if a is None or b is None else f"{a / b:7.1f}x"


HEADER = f"{'op':44s} {'ours':>12s} {'reference':>12s} {'ref/ours':>8s}  {'best peer':>13s} {'peer':>12s} {'peer/ours':>9s}"


def format_row(e):
    note = f"  [{e['reference_note']}]" if e["reference_note"] else ""
    err = f"  [ours failed: {e['ours_error']}]" if "ours_error" in e else ""
    err += "".join(f"  [{peer} not timed: {why}]" for peer, why in e.get("peers_not_timed", {}).items())
    return (f"{e['name']:44s} {fmt_t(e['ours_s']):>12s} {fmt_t(e['reference_s']):>12s} "
            f"{fmt_ratio(e['reference_s'], e['ours_s']):>8s}  {e['peer'] or '-':>13s} {fmt_t(e['peer_s']):>12s} "
            f"{fmt_ratio(e['peer_s'], e['ours_s']):>9s}{note}{err}")


def fwd_bwd(fn, *inputs):
    def run():
        out = fn()
        out.sum().backward()
        for t in inputs:
            t.grad = None
    return run


def neighbours(query, query_offsets, ref, ref_offsets, k, device):
    """Input indices for the aggregation rows, on the reference when this build has no kNN kernel."""
    backend = "native" if registered("knn", device) else "reference"
    with ops.use_backend(backend):
        return ops.knn(query, query_offsets, ref, ref_offsets, k)[0]


def model_rows(b, device):
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(B, N, 3, generator=gen).to(device)
    pts_np = pts.cpu().numpy()
    flat = pts.reshape(-1, 3)
    off = _checks.dense_offsets(B, N, device)
    sub = 8  # reference FPS runs 8 of the 128 patches
    b.row(f"fps {B}x{N}->{N // 2}", "fps", lambda: ops.fps_dense(pts, N // 2),
          (lambda: ops.fps_dense(pts[:sub], N // 2), B / sub), f"{sub} patches x{B // sub}",
          "fps_batch" if device.type == "cpu" else "fps_batch_t",
          (pts_np, N // 2) if device.type == "cpu" else (pts, N // 2), lambda picks: fps_from(pts, picks))
    for k in (16, 9, 3):
        b.row(f"knn {B}x{N} k={k}", "knn", lambda k=k: ops.knn_dense(pts, pts, k), lambda k=k: ops.knn_dense(pts, pts, k),
              peer_task="knn" if device.type == "cpu" else "knn_t",
              peer_args=_knn_peer_args(pts, k, device), expected=lambda picks, k=k: ops.knn_dense(pts, pts, k)[0])
    coarse = pts[:, : N // 2].contiguous()
    feat = torch.randn(B, N // 2, 256, device=device, requires_grad=True)
    interp = lambda: ops.three_nn_interpolate(pts, coarse, feat)
    b.row(f"three_nn_interpolate {B}x{N // 2}->{N} C=256", "interpolate", interp, interp)
    b.row("  (fwd+bwd)", "interpolate_backward", fwd_bwd(interp, feat), fwd_bwd(interp, feat))
    idx9 = neighbours(flat, off, flat, off, 9, device)
    u = torch.randn(B * N, 1024, device=device, requires_grad=True)
    lap = lambda: ops.edge_relu_mean(u, idx9)
    b.row(f"edge_relu_mean N={B * N} C=1024 k=9", "edge_relu_mean", lap, lap)
    b.row("  (fwd+bwd)", "edge_relu_mean_backward", fwd_bwd(lap, u), fwd_bwd(lap, u))
    half_off = _checks.dense_offsets(B, N // 2, device)
    idx16 = neighbours(coarse.reshape(-1, 3), half_off, flat, off, 16, device)
    x = torch.randn(B * N, 256, device=device, requires_grad=True)
    gmax = lambda: ops.gather_max(x, idx16)
    b.row(f"gather_max {B * N // 2}x16 C=256", "gather_max", gmax, gmax)
    b.row("  (fwd+bwd)", "gather_max_backward", fwd_bwd(gmax, x), fwd_bwd(gmax, x))
    idx16s = neighbours(flat, off, flat, off, 16, device)
    # On CUDA also in bf16: inference runs it so, and there the kernel's register use differs most.
    for dtype, tag in [(torch.float32, "")] + ([(torch.bfloat16, " bf16")] if device.type == "cuda" else []):
        g = torch.randn(B * N, 64, device=device, dtype=dtype, requires_grad=True)
        offset = torch.randn(B * N, 16, 3, device=device, dtype=dtype, requires_grad=True)
        weight = torch.randn(64, 3, device=device, dtype=dtype, requires_grad=True)
        gol = lambda g=g, offset=offset, weight=weight: ops.gather_offset_linear(g, idx16s, offset, weight)
        b.row(f"gather_offset_linear {B * N}x16 C=64{tag}", "gather_offset_linear", gol, gol)
        b.row("  (fwd+bwd)", "gather_offset_linear_backward", fwd_bwd(gol, g, offset, weight),
              fwd_bwd(gol, g, offset, weight))
    # The PN-conv's pooling over the rows its second product wrote, at the model's widths (the MSEC
    # stream's d_fused = 256 and 1024 on CUDA), in the dtype inference runs.
    widths = [(16, 64), (9, 256)] + ([(9, 1024)] if device.type == "cuda" else [])
    dtype, tag = (torch.bfloat16, " bf16") if device.type == "cuda" else (torch.float32, "")
    for k, c in widths:
        h = torch.randn(B * N, k, c, device=device, dtype=dtype)
        pool = lambda h=h: ops.neighbour_max(h, relu=True)
        # against amax + relu, what the layers ran before (the reference op's argmax + gather is slower)
        b.row(f"neighbour_max {B * N}x{k} C={c}{tag}", "neighbour_max", pool, lambda h=h: torch.relu(h.amax(1)))
    if device.type == "cuda":  # the MSEC stream's first PN-conv layer at d_fused = 1024
        g, offset, weight = (torch.randn(*shape, device=device, dtype=torch.bfloat16)
                             for shape in [(B * N, 1024), (B * N, 9, 3), (1024, 3)])
        gol = lambda: ops.gather_offset_linear(g, idx9, offset, weight, relu=True)
        b.row(f"gather_offset_linear {B * N}x9 C=1024 bf16", "gather_offset_linear", gol, gol)


def _knn_peer_args(pts, k, device):
    if device.type == "cuda":
        return (pts, pts, k)
    # CPU trees work per patch: build and query all 128 of them
    return (_PerPatch(pts.cpu().numpy()), None, k)


class _PerPatch:
    """Marks a batch of patches for the CPU tree peers (one tree per patch)."""
    def __init__(self, arr):
        self.arr = arr


def cloud_rows(b, device, quick):
    gen = torch.Generator().manual_seed(1)
    n = 100_000
    cloud = torch.rand(n, 3, generator=gen).to(device)
    cloud_np = cloud.cpu().numpy()
    one = torch.tensor([n], dtype=torch.int32, device=device)
    m = 25_000
    ref_m = 200 if quick else 1000
    b.row(f"fps one cloud {n}->{m}", "fps",
          lambda: ops.fps(cloud, one, torch.tensor([m], dtype=torch.int32, device=device), total_samples=m),
          (lambda: ops.fps(cloud, one, torch.tensor([ref_m], dtype=torch.int32, device=device)), m / ref_m),
          f"{ref_m} samples x{m // ref_m}", "fps_cloud", (cloud_np, m), lambda picks: fps_from(cloud[None], picks))
    ref_q = 512 if quick else 2048
    qoff = torch.tensor([ref_q], dtype=torch.int32, device=device)
    b.row(f"knn one cloud {n} k=16", "knn", lambda: ops.knn(cloud, one, cloud, one, 16),
          (lambda: ops.knn(cloud[:ref_q], qoff, cloud, one, 16), n / ref_q), f"{ref_q} queries x{n // ref_q}",
          "knn" if device.type == "cpu" else "knn_t",
          (cloud_np, cloud_np, 16) if device.type == "cpu" else (cloud[None], cloud[None], 16),
          lambda picks: ops.knn(cloud, one, cloud, one, 16)[0])
    q = cloud[:400].contiguous()
    q_off = torch.tensor([400], dtype=torch.int32, device=device)
    ref_q = 50 if quick else 100
    b.row(f"knn one cloud {n}, 400 queries k=700", "knn", lambda: ops.knn(q, q_off, cloud, one, 700),
          (lambda: ops.knn(q[:ref_q], torch.tensor([ref_q], dtype=torch.int32, device=device), cloud, one, 700),
           400 / ref_q), f"{ref_q} queries x{400 // ref_q}",
          "knn" if device.type == "cpu" else "knn_t",
          (cloud_np, cloud_np[:400], 700) if device.type == "cpu" else (cloud[None], q[None], 700),
          lambda picks: ops.knn(q, q_off, cloud, one, 700)[0])


def skewed_fps_rows(b, device):
    """FPS over a batch of 200 small segments and one large one: a kernel that sizes its work from the
    mean segment must not starve the large one."""
    sizes = torch.tensor([64] * 200 + [20_000])
    gen = torch.Generator().manual_seed(3)
    pts = torch.rand(int(sizes.sum()), 3, generator=gen).to(device)
    half = sizes // 2
    offsets, samples = _checks.segment_offsets(sizes, device), _checks.segment_offsets(half, device)
    total = int(half.sum())
    run = lambda: ops.fps(pts, offsets, samples, total_samples=total)
    b.row("fps skewed batch 200x64 + 20000 -> half", "fps", run, run)


def cover_rows(b):
    """The patch cover's host step (`msecnet.inference.cover.replay`, CPU tensors on any device):
    one pass over 512 candidates with no bound, so every step runs (512 picks)."""
    from msecnet.inference.cover import POTENTIAL_ONE, TIE_BREAK_RANGE, replay
    gen = torch.Generator().manual_seed(2)
    m = 512
    potential = (torch.rand(m, generator=gen, dtype=torch.float64) * TIE_BREAK_RANGE * POTENTIAL_ONE).long()
    rows = torch.randperm(100_000, generator=gen)[:m]
    # each candidate's patch holds a few others, as neighbouring candidates' patches do
    among = (torch.rand(m, m, generator=gen) < 0.05) * torch.randint(0, POTENTIAL_ONE, (m, m), generator=gen)
    among.diagonal().fill_(POTENTIAL_ONE)
    no_bound = torch.tensor([-1, -1])
    b.row(f"cover replay {m} candidates, {m} steps (host)", "cover_replay",
          lambda: replay(potential, rows, no_bound, among), lambda: replay(potential, rows, no_bound, among))


def wrap_per_patch(peers):
    """Lets the CPU kNN peers take a _PerPatch batch (a loop of one tree per patch)."""
    for tasks in peers.values():
        if "knn" in tasks:
            single, picks = tasks["knn"]
            tasks["knn"] = (lambda ref, q, k, single=single: (
                [single(p, p, k) for p in ref.arr] if isinstance(ref, _PerPatch) else single(ref, q, k)),
                lambda out, *args, picks=picks: (np.stack([picks(o) for o in out]) if isinstance(out, list)
                                                 else picks(out)))


def machine_info(device):
    commit = git_commit()
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"device": str(device), "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
            "cpu": cpu, "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version(), "commit": commit}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--json", help="write the rows and machine info to this file")
    parser.add_argument("--quick", action="store_true", help="fewer repeats and smaller reference slices")
    parser.add_argument("--only", help="run only rows whose name contains one of these comma-separated texts (e.g. "
                                       "fps,edge_relu), with their (fwd+bwd) rows")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    bench = Bench(device, args.quick)
    wrap_per_patch(bench.peers)
    if args.only:  # a matching row keeps its "(fwd+bwd)" follower
        original, last, wanted = bench.row, {"matched": False}, args.only.split(",")

        def only_row(name, *a, **kw):
            if not name.startswith(" "):
                last["matched"] = any(text in name for text in wanted)
            return original(name, *a, **kw) if last["matched"] else None
        bench.row = only_row
    info = machine_info(device)
    print(json.dumps(info))
    print(HEADER)
    model_rows(bench, device)
    cloud_rows(bench, device, args.quick)
    skewed_fps_rows(bench, device)
    cover_rows(bench)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": info, "rows": bench.rows}, f, indent=1)


if __name__ == "__main__":
    main()

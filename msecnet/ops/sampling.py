"""Farthest point sampling (FPS) over packed segments.

Semantics (shared by the reference and both kernels, see csrc/msecnet.cpp): per segment, the first
sample is the local index `start`; each next sample is the point whose squared distance to the
chosen set is largest, ties to the lowest index. Distances are accumulated in float32 (float64 for
float64 input) so that CPU and CUDA choose the same indices. Asking for more samples than a segment
has points is an error.
"""
import torch

from . import _backend, _checks
from ._lib import ops, register_fake


def _acc_dtype(dtype):
    return torch.float64 if dtype == torch.float64 else torch.float32


def fps_reference(points, offsets, sample_offsets, start=0):
    """Pure-PyTorch FPS: one Python loop per sample, the definition the kernels must equal."""
    out = []
    seg_begin, samp_begin = 0, 0
    for seg_end, samp_end in zip(offsets.tolist(), sample_offsets.tolist()):
        pts = points[seg_begin:seg_end].to(_acc_dtype(points.dtype))
        dist = torch.full((pts.shape[0],), float("inf"), dtype=pts.dtype, device=pts.device)
        current = start
        for _ in range(samp_end - samp_begin):
            out.append(seg_begin + current)
            d = pts - pts[current]
            dist = torch.minimum(dist, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])
            current = int(torch.argmax(dist))  # first maximum = lowest index
        seg_begin, samp_begin = seg_end, samp_end
    return torch.tensor(out, dtype=torch.int64, device=points.device)


def _check_fps(points, offsets, sample_offsets, start, on_device):
    _checks.check_points("points", points, on_device=on_device)
    _checks.check_offsets("offsets", offsets, points.device, points.shape[0])
    _checks.check_offsets("sample_offsets", sample_offsets, points.device)
    if offsets.numel() != sample_offsets.numel():
        raise ValueError(f"offsets has {offsets.numel()} segments but sample_offsets has {sample_offsets.numel()}")
    _checks.check_integer("start", start, minimum=0)  # a local index
    if _checks._inspect_values(offsets):
        sizes = torch.diff(offsets, prepend=offsets.new_zeros(1))
        counts = torch.diff(sample_offsets, prepend=sample_offsets.new_zeros(1))
        if bool((counts > sizes).any()):
            s = int((counts > sizes).nonzero()[0])
            raise ValueError(f"segment {s} has {int(sizes[s])} points but {int(counts[s])} samples were asked for")
        if bool(((counts > 0) & (sizes <= start)).any()):
            raise ValueError(f"start={start} is outside a segment that has to be sampled")


def fps(points, offsets, sample_offsets, start=0, total_samples=None):
    """FPS on packed segments. `offsets`/`sample_offsets`: int32 cumulative ends. Returns int64
    global row indices of shape (sample_offsets[-1],). Pass `total_samples` to avoid reading
    sample_offsets[-1] back from the GPU."""
    return _fps(points, offsets, sample_offsets, start, total_samples, on_device=True)


def _fps(points, offsets, sample_offsets, start, total_samples, on_device):
    _check_fps(points, offsets, sample_offsets, start, on_device)
    if total_samples is None:
        total_samples = int(sample_offsets[-1]) if sample_offsets.numel() else 0
    if not _backend.native():
        return fps_reference(points, offsets, sample_offsets, start)
    return ops().fps(points.contiguous(), offsets.contiguous(), sample_offsets.contiguous(), total_samples, start)


def fps_dense(points, num_samples, start=0):
    """FPS on a dense batch (B, N, 3): returns (B, num_samples) int64 indices local to each cloud.
    On CUDA nothing waits for the device (no value checks: see `_checks.check_points`)."""
    _checks.check_points("points", points, dims=3, on_device=False)
    batch, n, _ = points.shape
    _checks.check_integer("num_samples", num_samples, minimum=0)
    if num_samples > n:
        raise ValueError(f"num_samples must be in [0, {n}] for clouds of {n} points, got {num_samples}")
    offsets = _checks.dense_offsets(batch, n, points.device)
    sample_offsets = _checks.dense_offsets(batch, num_samples, points.device)
    idx = _fps(points.reshape(-1, 3), offsets, sample_offsets, start, batch * num_samples, on_device=False)
    base = torch.arange(batch, device=points.device).unsqueeze(1) * n
    return idx.view(batch, num_samples) - base


@register_fake("fps")
def _fps_fake(points, offsets, sample_offsets, total_samples, start):
    return points.new_empty((total_samples,), dtype=torch.int64)

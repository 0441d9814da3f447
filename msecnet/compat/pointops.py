"""A drop-in for the Point-Transformer "pointops" package that the MSECNet authors vendor:
`import msecnet.compat.pointops as pointops` and the usual calls (`pointops.furthestsampling`,
`pointops.knnquery`, `pointops.queryandgroup`, `pointops.interpolation`, ...) run on msecnet's
kernels, on the CPU and on CUDA, in any dtype msecnet supports.

Packed batches as in pointops: xyz (n, 3), feat (n, c), offset (b,) int32 cumulative segment ends
without a leading zero.

Behaviour that code may depend on, reproduced:
- indices come back as int32; `knnquery` returns the Euclidean distance (sqrt of the squared one);
- FPS starts at each segment's first point;
- in a segment with fewer than nsample points the extra kNN slots hold the segment's first row and
  distance sqrt(1e10) (the vendored copy), so `interpolation` gives those slots a tiny weight;
- `new_xyz=None` means new_xyz = xyz; `queryandgroup` computes idx by knnquery when idx is None.
Not reproduced (deliberately): ties are broken by the lowest index (CPU and CUDA agree); FPS keeps
+inf rather than 1e10 as its initial distance (differs only for clouds spanning more than 1e5
units); ops run on the current CUDA stream; inputs are checked; gathers have deterministic backward
passes (no atomics). Like pointops, gradients flow to features (and, through grouping, to xyz), not
through the neighbour search.
"""
import torch

from msecnet import ops as _ops

MISSING_DIST2 = 1e10  # the squared distance the vendored pointops writes into short-segment slots


def _ref_segment_starts(new_offset, offset, rows):
    """For each of `rows` query rows (packed by new_offset): the first xyz row (packed by offset) of
    its segment."""
    seg = torch.searchsorted(new_offset.long(), torch.arange(rows, device=new_offset.device), right=True)
    starts = torch.cat([offset.new_zeros(1), offset[:-1]]).long()
    return starts[seg]


def _int32(name, offset):
    """pointops' offsets as int32, refusing what `.int()` would change silently: float offsets
    (truncated) and int64 values past 2**31 - 1 (wrapped)."""
    if offset.dtype.is_floating_point or offset.is_complex() or offset.dtype == torch.bool:
        raise TypeError(f"{name} must hold integers (cumulative segment ends), got {offset.dtype}")
    if offset.dtype != torch.int32 and offset.numel() and not torch.compiler.is_compiling():
        if int(offset.max()) > torch.iinfo(torch.int32).max:
            raise ValueError(f"{name} holds values past 2**31 - 1; clouds that large are not supported")
    return offset.int()


def _take_rows(x, idx):
    """x[idx] for an int index of any shape, through msecnet's gather (deterministic backward)."""
    flat = idx.reshape(-1, 1).long()
    rows = _ops.interpolate(x, flat, torch.ones(flat.shape, dtype=x.dtype, device=x.device))
    return rows.view(*idx.shape, x.shape[1])


def furthestsampling(xyz, offset, new_offset):
    """FPS per segment; returns (new_offset[-1],) int32 global indices."""
    total = int(new_offset[-1]) if new_offset.numel() else 0  # pointops reads it back too
    return _ops.fps(xyz, _int32("offset", offset), _int32("new_offset", new_offset), start=0,
                    total_samples=total).int()


def knnquery(nsample, xyz, new_xyz, offset, new_offset):
    """nsample nearest xyz rows of each new_xyz row in its segment: (idx (m, nsample) int32,
    dist (m, nsample) Euclidean, ascending)."""
    if new_xyz is None:
        new_xyz = xyz
    with torch.no_grad():
        idx, dist2 = _ops.knn(new_xyz.contiguous(), _int32("new_offset", new_offset), xyz.contiguous(),
                              _int32("offset", offset), nsample)
        missing = idx < 0
        starts = _ref_segment_starts(new_offset, offset, new_xyz.shape[0]).unsqueeze(1)
        idx = torch.where(missing, starts, idx)
        dist2 = dist2.masked_fill(missing, MISSING_DIST2)
    return idx.int(), torch.sqrt(dist2)


def grouping(feat, idx):
    """feat rows gathered by idx (m, nsample) -> (m, nsample, c)."""
    return _take_rows(feat, idx)


def queryandgroup(nsample, xyz, new_xyz, feat, idx, offset, new_offset, use_xyz=True):
    """Neighbourhoods of new_xyz: (m, nsample, 3 + c) = [xyz_j - new_xyz_i, feat_j] (just feat_j
    without use_xyz)."""
    if new_xyz is None:
        new_xyz = xyz
    if idx is None:
        idx, _ = knnquery(nsample, xyz, new_xyz, offset, new_offset)
    grouped_feat = _take_rows(feat, idx)
    if not use_xyz:
        return grouped_feat
    grouped_xyz = _take_rows(xyz, idx) - new_xyz.unsqueeze(1)
    return torch.cat([grouped_xyz.to(grouped_feat.dtype), grouped_feat], -1)


def interpolation(xyz, new_xyz, feat, offset, new_offset, k=3):
    """feat (n, c) at xyz carried to new_xyz (m, 3): k-NN weights 1/(d + 1e-8), normalised."""
    idx, dist = knnquery(k, xyz, new_xyz, offset, new_offset)
    recip = 1.0 / (dist.float() + 1e-8)
    weight = (recip / recip.sum(1, keepdim=True)).to(feat.dtype)
    return _ops.interpolate(feat, idx.long(), weight)


class _PointopsFunction:
    """pointops exposes its ops as autograd Function classes too; code calls `Class.apply(...)`."""

    def __init_subclass__(cls, fn, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.apply = staticmethod(fn)


class FurthestSampling(_PointopsFunction, fn=furthestsampling):
    pass


class KNNQuery(_PointopsFunction, fn=knnquery):
    pass


class Grouping(_PointopsFunction, fn=grouping):
    pass


class Interpolation(_PointopsFunction, fn=interpolation):
    pass


interpolation2 = Interpolation.apply

__all__ = ["furthestsampling", "knnquery", "grouping", "queryandgroup", "interpolation", "interpolation2",
           "FurthestSampling", "KNNQuery", "Grouping", "Interpolation", "MISSING_DIST2"]

"""Classical normal estimators on our kNN: PCA (Hoppe et al. 1992: the eigenvector of the smallest
eigenvalue of the neighbourhood covariance) and jet fitting (Cazals & Pouget 2005, order 2: least
squares z = f(x, y) in the neighbourhood's PCA frame, normal of the fitted surface at the point).

Batched torch on any device; neighbourhoods come from `msecnet.ops.knn` (the query point is its own
neighbour 0, as in Open3D and CGAL). Neighbourhood sizes in the literature: PCPNet (Guerrero et al.
2018) ran both with small / medium / large neighbourhoods of 18 / 112 / 450 points, DeepFit's
baseline scripts (CGAL jet/PCA) add 128 / 256 / 512 / 1024, and the PCA/Jet rows quoted by later
papers (MSECNet's Table 1 included) come from those runs; Open3D's examples use 30. Our benchmark
table runs k = 16, 32, 64, 128, 256 (`benchmarks/bench_baselines.py`).
"""

import numpy as np
import torch

from . import ops
from .inference.estimate import array_tensor, check_real, distinct_points, normalised
from .ops import _checks
from .utils import TooFewPointsError

METHODS = ("pca", "jet")
DEFAULT_K = {"pca": 16, "jet": 16}
JET_TERMS = 6  # 1, x, y, x^2, xy, y^2
_CHUNK_ELEMENTS = 1 << 22  # neighbour coordinates per processing chunk (bounds memory)


def _as_points(points, device):
    if not isinstance(points, torch.Tensor):  # arrays and nested lists, as estimate_normals takes them
        array = np.asarray(points)
        if array.dtype.kind not in "fiub":
            raise TypeError(f"points must be a numeric (n, 3) array or tensor, got {type(points).__name__} "
                            f"of dtype {array.dtype}")
        points = array_tensor(array)
    check_real(points)
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {tuple(points.shape)}")
    if not points.is_floating_point():
        points = points.float()
    if points.dtype not in (torch.float32, torch.float64):
        points = points.float()
    return points.to(device) if device is not None else points


def neighbourhoods(points, k, query_idx=None):
    """kNN rows (m, k) of `points` for the query rows (all points by default). float64 clouds on
    CUDA are searched in float32 (the widest type of the CUDA kNN; `estimate_normals_classical`
    centres and scales them first, so the coordinates keep their precision); the fits run in the
    caller's dtype."""
    n = points.shape[0]
    if points.is_cuda and points.dtype == torch.float64:
        points = points.float()
    offsets = torch.tensor([n], dtype=torch.int32, device=points.device)
    query = points if query_idx is None else points[query_idx]
    # The native kernels take every query at once; the pure-PyTorch reference materialises
    # (queries x n) distances, so it gets query blocks that keep that matrix near 2^24 entries.
    step = max(1, query.shape[0]) if ops.get_backend() == "native" else max(1, (1 << 24) // max(n, 1))
    blocks = []
    for s in range(0, max(1, query.shape[0]), step):  # an empty query still gets its (0, k) block
        q = query[s:s + step]
        q_offsets = torch.tensor([q.shape[0]], dtype=torch.int32, device=points.device)
        blocks.append(ops.knn(q, q_offsets, points, offsets, k)[0])
    return torch.cat(blocks) if len(blocks) > 1 else blocks[0]


def _local_frames(nbrs):
    """Centred neighbourhoods (m, k, 3) -> eigenvectors (m, 3, 3), columns by ascending eigenvalue."""
    centred = nbrs - nbrs.mean(1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred / nbrs.shape[1]
    return torch.linalg.eigh(cov)[1]


def _pca_normals(nbrs, _centre):
    return _local_frames(nbrs)[:, :, 0]


def _jet_normals(nbrs, centre):
    frame = _local_frames(nbrs)
    # frame columns: (e3 = smallest, e2, e1); local coordinates (x, y) on e1, e2, height z on e3
    local = (nbrs - centre[:, None, :]) @ frame
    scale = local.abs().amax(dim=(1, 2)).clamp_min(torch.finfo(local.dtype).tiny)[:, None, None]
    local = local / scale  # conditioning only: a uniform scale leaves the normal direction unchanged
    x, y, z = local[..., 2], local[..., 1], local[..., 0]
    design = torch.stack([torch.ones_like(x), x, y, x * x, x * y, y * y], -1)
    # The 6 x 6 solve in float64 whatever the fit's dtype: a float32 Gram matrix of a neighbourhood
    # near a line is singular to float32 rounding, however small the ridge
    gram = (design.transpose(1, 2) @ design).double()
    ridge = 1e-10 * torch.eye(JET_TERMS, dtype=gram.dtype, device=gram.device)
    rhs = (design.transpose(1, 2) @ z[..., None]).double()
    coef = torch.linalg.solve(gram + ridge, rhs)[..., 0].to(local.dtype)
    normal_local = torch.stack([torch.ones_like(coef[:, 0]), -coef[:, 2], -coef[:, 1]], 1)  # (e3, e2, e1)
    normal = (frame @ normal_local[..., None])[..., 0]
    return normal / normal.norm(dim=1, keepdim=True)


_ESTIMATORS = {"pca": _pca_normals, "jet": _jet_normals}


def estimate_normals_classical(points, method="pca", k=None, query_idx=None, device=None,
                               dtype=torch.float64):
    """Unoriented unit normals (m, 3) by `method` ("pca" or "jet") from the k nearest neighbours.
    `points` (n, 3) tensor or array; `query_idx` restricts the estimate to those rows (the answer is
    the same as the full estimate at those rows); `device` moves the work (default: the points');
    the fits run in `dtype` (float64 by default, for accuracy). Returns a tensor on that device."""
    if method not in _ESTIMATORS:
        raise ValueError(f"unknown classical method {method!r}; choose one of {', '.join(METHODS)}")
    k = DEFAULT_K[method] if k is None else k
    minimum = JET_TERMS if method == "jet" else 3
    if not _checks.is_integer(k) or k < minimum:  # numpy integers are fine
        raise ValueError(f"{method} needs an integer k >= {minimum} neighbours, got {k!r}")
    points = _as_points(points, device)
    n = points.shape[0]
    if n < k:
        raise TooFewPointsError(f"the cloud has {n} points but k = {k} neighbours were asked for; use a smaller --k")
    _checks.check_points("points", points)  # before a NaN spreads through the centre to every row
    # Normals depend on neither position nor scale: centred in float64 and scaled by a power of two
    # (as for MSECNet), so a georeferenced scan keeps its precision in the kNN and in float32 fits,
    # and the squared distances of float32 clouds near 1e20 or 1e-30 wide do not overflow or underflow
    points = normalised(points, points.device, points.dtype)
    # Copies of a point are one position: k neighbours holding a few positions fit no plane (a cloud
    # stored twice over gave half its normals tens of degrees off). Each row is estimated as its first copy.
    points, copy_of, _ = distinct_points(points)
    if points.shape[0] < k:
        raise TooFewPointsError(f"the cloud has {n} points but only {points.shape[0]} distinct positions, fewer "
                                f"than k = {k} neighbours; use a smaller --k")
    if query_idx is not None:
        query_idx = torch.as_tensor(query_idx, device=points.device)
        if query_idx.numel() and (query_idx.is_floating_point() or query_idx.is_complex()
                                  or query_idx.dtype == torch.bool):  # [] comes as float32
            # a cast would truncate 1.5 to row 1 and read a mask's True/False as rows 1 and 0
            raise ValueError(f"query_idx must be integer row indices, got {str(query_idx.dtype).replace('torch.', '')}"
                             " (for a boolean mask pass np.flatnonzero(mask))")
        query_idx = query_idx.long()
    query_idx = copy_of if query_idx is None else copy_of[query_idx]
    idx = neighbourhoods(points, k, query_idx)
    centres = points[query_idx]
    estimator = _ESTIMATORS[method]
    out = torch.empty((idx.shape[0], 3), dtype=dtype, device=points.device)
    step = max(1, _CHUNK_ELEMENTS // (k * 3))
    for s in range(0, idx.shape[0], step):
        nbrs = points[idx[s:s + step]].to(dtype)
        out[s:s + step] = estimator(nbrs, centres[s:s + step].to(dtype))
    return out

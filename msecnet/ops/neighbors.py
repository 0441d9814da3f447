"""k nearest neighbours within packed segments.

Semantics: for every query row, the k reference rows of the same segment with the smallest squared
Euclidean distance, ascending, ties to the lowest index; the query itself is neighbour 0 when the
sets coincide. When a segment has fewer than k reference points the remaining slots hold index -1
and distance +inf. Distances are float32 for half/bfloat16/float32 input and float64 for float64.
No k limit and no N x N matrix: memory is bounded by the output. The distances are differentiable
with respect to query and ref (the picks held fixed, as the reference's sort holds them), so a 3-NN
interpolation's weights pass gradients to the coordinates on every backend.
"""
import torch

from . import _backend, _checks
from ._lib import ops, register_fake, register_python_autograd


def _dist_dtype(dtype):
    return torch.float64 if dtype == torch.float64 else torch.float32


def knn_reference(query, query_offsets, ref, ref_offsets, k, chunk=4096):
    """Pure-PyTorch kNN: exact squared distances (dx*dx + dy*dy + dz*dz), stable sort."""
    acc = _dist_dtype(query.dtype)
    idx = torch.full((query.shape[0], k), -1, dtype=torch.int64, device=query.device)
    dist = torch.full((query.shape[0], k), float("inf"), dtype=acc, device=query.device)
    q_begin, r_begin = 0, 0
    for q_end, r_end in zip(query_offsets.tolist(), ref_offsets.tolist()):
        r = ref[r_begin:r_end].to(acc)
        kk = min(k, r_end - r_begin)
        for c in range(q_begin, q_end, chunk):
            q = query[c:min(c + chunk, q_end)].to(acc)
            d = q[:, None, :] - r[None, :, :]
            d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
            val, order = torch.sort(d2, dim=1, stable=True)
            idx[c:c + q.shape[0], :kk] = order[:, :kk] + r_begin
            dist[c:c + q.shape[0], :kk] = val[:, :kk]
        q_begin, r_begin = q_end, r_end
    return idx, dist


def knn(query, query_offsets, ref, ref_offsets, k):
    """kNN on packed segments: returns (idx (m, k) int64 global rows of `ref`, dist2 (m, k)).

    Under torch.compile the value checks (NaN/Inf, offset contents) are skipped so the graph has no
    breaks; the kernels still check shapes, dtypes, devices and offsets (the CPU kernel NaN/Inf too)."""
    _checks.check_integer("k", k)
    if not torch.compiler.is_compiling():
        _check_pair(query, ref, dims=2, on_device=True)
        _checks.check_offsets("query_offsets", query_offsets, query.device, query.shape[0])
        _checks.check_offsets("ref_offsets", ref_offsets, ref.device, ref.shape[0])
        if query_offsets.numel() != ref_offsets.numel():
            raise ValueError(f"query_offsets has {query_offsets.numel()} segments, ref_offsets {ref_offsets.numel()}")
    if not _backend.native():
        return knn_reference(query, query_offsets, ref, ref_offsets, k)
    return ops().knn(query.contiguous(), query_offsets.contiguous(), ref.contiguous(), ref_offsets.contiguous(), k)


def _check_pair(query, ref, dims, on_device):
    """query and ref: point tensors of one device and dtype (values checked as `check_points` says)."""
    _checks.check_same_device(query=query, ref=ref)
    _checks.check_points("query", query, dims=dims, on_device=on_device)
    _checks.check_points("ref", ref, dims=dims, on_device=on_device)
    if query.dtype != ref.dtype:
        raise TypeError(f"query ({query.dtype}) and ref ({ref.dtype}) must have the same dtype")


def knn_dense_rows(query, ref, k):
    """kNN on dense batches query (B, M, 3), ref (B, N, 3) as packed rows: (idx (B*M, k) int64 rows
    of ref.reshape(-1, 3), -1 past a short cloud; dist2 (B*M, k)). What gathers from flattened
    features want, without a round trip through local indices. On CUDA the equal segment sizes
    plan the search on the device, so no call waits for the GPU (and coordinates are not checked for
    NaN/Inf there: see `_checks.check_points`)."""
    _checks.check_integer("k", k)
    if not torch.compiler.is_compiling():
        _check_pair(query, ref, dims=3, on_device=False)
    if query.shape[0] != ref.shape[0]:
        raise ValueError(f"query has batch {query.shape[0]} but ref has batch {ref.shape[0]}")
    batch, m, _ = query.shape
    n = ref.shape[1]
    if not _backend.native():
        return knn_reference(query.reshape(-1, 3), _checks.dense_offsets(batch, m, query.device),
                             ref.reshape(-1, 3), _checks.dense_offsets(batch, n, ref.device), k)
    return ops().knn_batched(query.contiguous(), ref.contiguous(), k)


def knn_dense(query, ref, k):
    """kNN on dense batches query (B, M, 3), ref (B, N, 3): returns (idx (B, M, k) int64 local to
    each cloud, -1 past a short cloud; dist2 (B, M, k))."""
    idx, dist = knn_dense_rows(query, ref, k)
    batch, m, n = query.shape[0], query.shape[1], ref.shape[1]
    idx = idx.view(batch, m, k)
    base = torch.arange(batch, device=idx.device).view(batch, 1, 1) * n
    # In place (idx is ours): a missing neighbour's -1 minus its base stays negative, clamped back to -1.
    return idx.sub_(base).clamp_(min=-1), dist.view(batch, m, k)


@register_fake("knn")
def _knn_fake(query, query_offsets, ref, ref_offsets, k):
    shape = (query.shape[0], k)
    return (query.new_empty(shape, dtype=torch.int64), query.new_empty(shape, dtype=_dist_dtype(query.dtype)))


@register_fake("knn_batched")
def _knn_batched_fake(query, ref, k):
    shape = (query.shape[0] * query.shape[1], k)
    return (query.new_empty(shape, dtype=torch.int64), query.new_empty(shape, dtype=_dist_dtype(query.dtype)))


def _dist_backward(query, ref, idx, grad_dist, needs_query, needs_ref):
    """Gradients of dist2[i, j] = |query[i] - ref[idx[i, j]]|^2 for rows (m, 3) / (n, 3); missing
    neighbours (-1, +inf) pass none."""
    if ref.shape[0] == 0:  # every slot is missing, and there is no row 0 to stand in for the picks
        return (torch.zeros_like(query) if needs_query else None), (torch.zeros_like(ref) if needs_ref else None)
    acc = grad_dist.dtype
    picked = idx.clamp(min=0)
    g = torch.where(idx >= 0, grad_dist, 0)[..., None] * 2
    diff = query.to(acc)[:, None, :] - ref.to(acc)[picked]
    grad_query = (g * diff).sum(1).to(query.dtype) if needs_query else None
    grad_ref = None
    if needs_ref:
        grad_ref = torch.zeros(ref.shape, dtype=acc, device=ref.device)
        grad_ref = grad_ref.index_add_(0, picked.reshape(-1), (-g * diff).reshape(-1, 3)).to(ref.dtype)
    return grad_query, grad_ref


def _knn_setup(ctx, inputs, output):
    query, _, ref, _, _ = inputs
    ctx.save_for_backward(query, ref, output[0])


def _knn_backward(ctx, _grad_idx, grad_dist):
    query, ref, idx = ctx.saved_tensors
    grad_query, grad_ref = _dist_backward(query, ref, idx, grad_dist, *ctx.needs_input_grad[0:3:2])
    return grad_query, None, grad_ref, None, None


def _knn_batched_setup(ctx, inputs, output):
    query, ref, _ = inputs
    ctx.save_for_backward(query, ref, output[0])


def _knn_batched_backward(ctx, _grad_idx, grad_dist):
    query, ref, idx = ctx.saved_tensors
    grad_query, grad_ref = _dist_backward(query.reshape(-1, 3), ref.reshape(-1, 3), idx, grad_dist,
                                          *ctx.needs_input_grad[:2])
    return (None if grad_query is None else grad_query.view(query.shape),
            None if grad_ref is None else grad_ref.view(ref.shape), None)


register_python_autograd("knn", _knn_backward, _knn_setup)
register_python_autograd("knn_batched", _knn_batched_backward, _knn_batched_setup)

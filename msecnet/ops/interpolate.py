"""Inverse-distance interpolation of features through a neighbour index (3-NN in MSECNet).

out[i] = sum_j weight[i, j] * feat[idx[i, j]]; slots with idx -1 contribute nothing. The weights of
MSECNet (and pointops) are w = 1 / (d + 1e-8) normalised over the neighbours, d the Euclidean
(not squared) distance: `inverse_distance_weights`.
"""
import torch

from . import _backend, _checks
from ._lib import ops, register_autograd, register_fake
from .neighbors import knn, knn_dense_rows

EPS = 1e-8


def interpolate_reference(feat, idx, weight):
    from .aggregate import _gather
    gathered, valid = _gather(feat, idx)  # (m, k, C): the tensor the kernel never builds
    return (gathered * (weight.unsqueeze(-1) * valid).to(feat.dtype)).sum(1)


def inverse_distance_weights(dist2):
    """Weights 1/(d + 1e-8), normalised per row; +inf distances (missing neighbours) get weight 0,
    and a row with no neighbour at all (a query whose reference segment is empty) all zeros."""
    d2 = dist2.float()
    # sqrt's gradient at 0 is inf (times the 0 of a coincident point's offset: NaN); there it is 0.
    # != 0, not > 0: a NaN or negative distance stays NaN, as sqrt makes it, rather than pass for 0
    moved = d2 != 0
    w = 1.0 / (torch.where(moved, d2, 1.0).sqrt().where(moved, 0.0) + EPS)
    total = w.sum(-1, keepdim=True)
    return torch.where(total > 0, w / total, 0.0).to(dist2.dtype)


def _check_interpolate(feat, idx, weight):
    if feat.dim() != 2:
        raise ValueError(f"feat must be (n, C), got shape {tuple(feat.shape)}")
    _checks.check_float("feat", feat)
    _checks.check_same_device(feat=feat, idx=idx, weight=weight)
    if idx.dim() != 2 or weight.shape != idx.shape:
        raise ValueError(f"idx and weight must both be (m, k); got {tuple(idx.shape)} and {tuple(weight.shape)}")
    if weight.dtype != feat.dtype:
        raise TypeError(f"weight ({weight.dtype}) must have the dtype of feat ({feat.dtype})")
    if not torch.compiler.is_compiling():  # data-dependent; the kernels check the range again
        _checks.check_index("idx", idx, feat.shape[0])


def interpolate(feat, idx, weight):
    """Weighted gather (m, C) of `feat` rows; differentiable in feat and weight."""
    _check_interpolate(feat, idx, weight)
    if not _backend.native():
        return interpolate_reference(feat, idx, weight)
    return ops().interpolate(feat.contiguous(), idx.contiguous(), weight.contiguous())


def three_nn_interpolate(query_xyz, ref_xyz, feat, k=3):
    """Carry dense features feat (B, N, C) at ref_xyz (B, N, 3) onto query_xyz (B, M, 3)."""
    batch, m, _ = query_xyz.shape
    if feat.dim() != 3 or feat.shape[:2] != ref_xyz.shape[:2]:  # a reshape would accept (1, B*N, C)
        raise ValueError(f"feat must be (B, N, C) = ({ref_xyz.shape[0]}, {ref_xyz.shape[1]}, C) like ref_xyz, "
                         f"got shape {tuple(feat.shape)}")
    rows, dist2 = knn_dense_rows(query_xyz, ref_xyz, k)
    out = interpolate(feat.reshape(batch * ref_xyz.shape[1], -1), rows, inverse_distance_weights(dist2).to(feat.dtype))
    return out.view(batch, m, -1)


def three_nn_interpolate_packed(query_xyz, query_offsets, ref_xyz, ref_offsets, feat, k=3):
    """Packed form of `three_nn_interpolate`."""
    if feat.dim() != 2 or feat.shape[0] != ref_xyz.shape[0]:
        raise ValueError(f"feat must be (n, C) with one row per ref_xyz row ({ref_xyz.shape[0]}), got shape "
                         f"{tuple(feat.shape)}")
    idx, dist2 = knn(query_xyz, query_offsets, ref_xyz, ref_offsets, k)
    return interpolate(feat, idx, inverse_distance_weights(dist2).to(feat.dtype))


@register_fake("interpolate")
def _interpolate_fake(feat, idx, weight):
    return feat.new_empty((idx.shape[0], feat.shape[1]))


@register_fake("interpolate_backward")
def _interpolate_backward_fake(grad_out, feat, idx, weight):
    return torch.empty_like(feat), torch.empty_like(weight)


def _setup(ctx, inputs, output):
    feat, idx, weight = inputs
    ctx.save_for_backward(feat, idx, weight)


def _backward(ctx, grad_out):
    feat, idx, weight = ctx.saved_tensors
    grad_feat, grad_weight = ops().interpolate_backward(grad_out.contiguous(), feat, idx, weight)
    return grad_feat, None, grad_weight


register_autograd("interpolate", _backward, _setup)

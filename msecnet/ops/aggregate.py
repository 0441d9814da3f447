"""Fused neighbour aggregations used by the MSECNet layers.

- `edge_relu_mean(u, idx)`: the adaptive Laplacian, mean over valid neighbours of relu(u_j - u_i).
- `gather_max(x, idx)`: max over neighbours of x_j (downsampling blocks), 0 where none is valid.
- `neighbour_max(x, relu=False)`: max over the k slots of each row of a dense (m, k, C) tensor (a
  PN-conv's pooling over the rows it built), NaN propagating; the gradient goes to the first
  maximal slot.
- `gather_offset_linear(g, idx, offset, weight, relu=False)`: the first layer of a PN-conv with its
  linear map hoisted to one per-point product: W [o_ij; x_j] = W_o o_ij + (W_f x)_j = offset @ W_o.T +
  g[idx], through relu when asked (the eval-mode layer, BatchNorm folded in). Invalid slots (idx -1)
  give zero rows.
idx rows are neighbourhoods (int64 rows of the input, -1 = none). Backward passes are
deterministic (no floating-point atomics).
"""
import torch

from . import _backend, _checks
from ._lib import ops, register_autograd, register_fake, register_python_autograd


def _gather(x, idx):
    """x[idx] (m, k, C) with zero rows at -1 slots (an extra zero row also makes empty x work)."""
    valid = (idx >= 0).unsqueeze(-1)
    padded = torch.cat([x, x.new_zeros(1, x.shape[1])])
    return padded[torch.where(idx >= 0, idx, x.shape[0])], valid


def edge_relu_mean_reference(u, idx):
    nb, valid = _gather(u, idx)
    count = valid.sum(1).clamp_min(1).to(u.dtype)
    return (torch.relu(nb - u.unsqueeze(1)) * valid).sum(1) / count


def gather_max_reference(x, idx):
    idx = torch.cat([idx, idx.new_full((idx.shape[0], 1), -1)], 1)  # an empty slot keeps k = 0 defined
    nb, valid = _gather(x, idx)
    masked = nb.masked_fill(~valid, float("-inf"))
    # the first maximal slot takes the whole gradient, as in the kernels (amax would split it among ties)
    out = masked.gather(1, masked.argmax(1, keepdim=True)).squeeze(1)
    return torch.where(valid.any(1), out, torch.zeros_like(out))


def neighbour_max_reference(x, relu=False):
    # argmax: the first maximal slot (a NaN's, where there is one) takes the whole gradient, as in the
    # kernels (amax would split it among ties, and spread a NaN over the row)
    out = x.gather(1, x.argmax(1, keepdim=True)).squeeze(1)
    return torch.relu(out) if relu else out


def gather_offset_linear_reference(g, idx, offset, weight, relu=False):
    nb, valid = _gather(g, idx)
    out = (nb + offset @ weight.t()) * valid
    return torch.relu(out) if relu else out


def _check_rows(name, x, idx, rows_match=False):
    if x.dim() != 2:
        raise ValueError(f"{name} must be (n, C), got shape {tuple(x.shape)}")
    _checks.check_float(name, x)
    _checks.check_same_device(**{name: x, "idx": idx})
    if idx.dim() != 2:
        raise ValueError(f"idx must be (m, k), got shape {tuple(idx.shape)}")
    if rows_match and idx.shape[0] != x.shape[0]:
        raise ValueError(f"idx has {idx.shape[0]} rows but {name} has {x.shape[0]}: one neighbourhood per row")
    if not torch.compiler.is_compiling():  # data-dependent; the kernels check the range again
        _checks.check_index("idx", idx, x.shape[0])


# The kernels keep per-channel counts of larger neighbours for the backward in uint8.
_MAX_COUNTED_NEIGHBOURS = 255


def edge_relu_mean(u, idx):
    _check_rows("u", u, idx, rows_match=True)
    differentiable = u.requires_grad and torch.is_grad_enabled()
    if not _backend.native() or (differentiable and idx.shape[1] > _MAX_COUNTED_NEIGHBOURS):
        return edge_relu_mean_reference(u, idx)  # beyond 255 neighbours autograd goes through the reference
    return ops().edge_relu_mean(u.contiguous(), idx.contiguous(), differentiable)[0]


def gather_max(x, idx):
    _check_rows("x", x, idx)
    if not _backend.native():
        return gather_max_reference(x, idx)
    return ops().gather_max(x.contiguous(), idx.contiguous())[0]


def neighbour_max(x, relu=False):
    if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[1] == 0:
        raise ValueError(f"x must be (m, k, C) with k >= 1 slots per row, got {getattr(x, 'shape', type(x))}")
    _checks.check_float("x", x)
    if not _backend.native():
        return neighbour_max_reference(x, relu)
    return ops().neighbour_max(x.contiguous(), bool(relu))


def gather_offset_linear(g, idx, offset, weight, relu=False):
    _check_rows("g", g, idx)
    if offset.shape != (*idx.shape, 3) or weight.shape != (g.shape[1], 3):
        raise ValueError(f"offset must be (m, k, 3) and weight (C, 3); got {tuple(offset.shape)}, {tuple(weight.shape)}")
    if not (offset.dtype == weight.dtype == g.dtype):
        raise TypeError(f"g, offset and weight must share a dtype; got {g.dtype}, {offset.dtype}, {weight.dtype}")
    if not _backend.native():
        return gather_offset_linear_reference(g, idx, offset, weight, relu)
    return ops().gather_offset_linear(g.contiguous(), idx.contiguous(), offset.contiguous(), weight.contiguous(),
                                      bool(relu))


# ---- fake kernels (shapes only), for torch.compile ----
@register_fake("edge_relu_mean")
def _edge_relu_mean_fake(u, idx, count_larger=False):
    return torch.empty_like(u), u.new_empty((u.shape[0] if count_larger else 0, u.shape[1]), dtype=torch.uint8)


@register_fake("edge_relu_mean_backward")
def _edge_relu_mean_backward_fake(grad_out, u, idx, larger):
    return torch.empty_like(u)


@register_fake("gather_max")
def _gather_max_fake(x, idx):
    shape = (idx.shape[0], x.shape[1])
    return x.new_empty(shape), x.new_empty(shape, dtype=torch.int64)


@register_fake("gather_max_backward")
def _gather_max_backward_fake(grad_out, argmax, idx, num_rows):
    return grad_out.new_empty((num_rows, grad_out.shape[1]))


@register_fake("neighbour_max")
def _neighbour_max_fake(x, relu=False):
    return x.new_empty((x.shape[0], x.shape[2]))


@register_fake("gather_offset_linear")
def _gather_offset_linear_fake(g, idx, offset, weight, relu=False):
    return g.new_empty((idx.shape[0], idx.shape[1], g.shape[1]))


@register_fake("gather_offset_linear_backward")
def _gather_offset_linear_backward_fake(grad_out, idx, offset, weight, num_rows):
    return grad_out.new_empty((num_rows, grad_out.shape[2])), torch.empty_like(offset), torch.empty_like(weight)


# ---- autograd ----
def _edge_setup(ctx, inputs, output):
    u, idx, _ = inputs
    ctx.save_for_backward(u, idx, output[1])
    ctx.mark_non_differentiable(output[1])


def _edge_backward(ctx, grad_out, _grad_larger):
    u, idx, larger = ctx.saved_tensors
    if larger.shape[0] != u.shape[0]:
        raise RuntimeError("edge_relu_mean was called with count_larger=False, which keeps nothing for the "
                           "backward; use msecnet.ops.edge_relu_mean, or pass count_larger=True")
    return ops().edge_relu_mean_backward(grad_out.contiguous(), u, idx, larger), None, None


def _max_setup(ctx, inputs, output):
    x, idx = inputs
    ctx.num_rows = x.shape[0]
    ctx.save_for_backward(output[1], idx)
    ctx.mark_non_differentiable(output[1])


def _max_backward(ctx, grad_out, _grad_argmax):
    argmax, idx = ctx.saved_tensors
    return ops().gather_max_backward(grad_out.contiguous(), argmax, idx, ctx.num_rows), None


def _neighbour_max_setup(ctx, inputs, output):
    x, relu = inputs
    ctx.relu = relu
    ctx.save_for_backward(x, output)


def _neighbour_max_backward(ctx, grad_out):
    """The whole gradient to the first slot holding the max (the first NaN where there is one); none
    where relu clipped it. The slot is found again by argmax (first of equal values, NaN propagating,
    as the kernels pick), so the forward writes no argmax."""
    x, out = ctx.saved_tensors
    first = x.argmax(1, keepdim=True)
    grad = torch.where(out <= 0, 0, grad_out) if ctx.relu else grad_out  # relu's backward, as torch.relu's
    return torch.zeros_like(x).scatter_(1, first, grad.unsqueeze(1).to(x.dtype)), None


def _gol_setup(ctx, inputs, output):
    g, idx, offset, weight, relu = inputs
    ctx.num_rows, ctx.relu = g.shape[0], relu
    ctx.save_for_backward(idx, offset, weight, output if relu else None)


def _gol_backward(ctx, grad_out):
    idx, offset, weight, out = ctx.saved_tensors
    if ctx.relu:  # relu's backward from its output, as torch.relu's: zero where out <= 0
        grad_out = torch.ops.aten.threshold_backward(grad_out, out, 0)
    grad_g, grad_offset, grad_weight = ops().gather_offset_linear_backward(
        grad_out.contiguous(), idx, offset, weight, ctx.num_rows)
    return grad_g, None, grad_offset, grad_weight, None


register_autograd("edge_relu_mean", _edge_backward, _edge_setup)
register_autograd("gather_max", _max_backward, _max_setup)
register_python_autograd("neighbour_max", _neighbour_max_backward, _neighbour_max_setup)  # in PyTorch ops
register_autograd("gather_offset_linear", _gol_backward, _gol_setup)

"""Building blocks of MSECNet (MSECNET.md §2-3), channel-last on flattened point rows.

Features travel as (B*N, C) tensors whose rows are the points of B equal-sized clouds; neighbour
indices are global rows of that flattening, so the fused ops of `msecnet.ops` apply directly and
every BatchNorm sees all (point[, neighbour]) entries, as the plain implementation's does.
Coordinates stay in the parameters' dtype (fp32 under autocast); only features become half.
"""
import itertools
import weakref
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from msecnet import ops

# Neighbourhoods whose points all coincide have a zero radius: their offsets are defined as zero.
_RADIUS_EPS = 1e-12
# Eval-mode PN-conv on the CPU works on about this many (centre, neighbour, channel) values at once.
_CPU_CHUNK_VALUES = 1 << 20


class Neighbourhood(NamedTuple):
    """k neighbours of every query row: `idx` (B*M, k) global rows of the reference cloud and the
    normalised offsets (B*M, k, 3) ô_ij = (p_j - p_i) / max_j' |p_j' - p_i|."""
    idx: torch.Tensor
    offset: torch.Tensor


class Interpolation(NamedTuple):
    """3-NN inverse-distance interpolation from a reference cloud onto query rows."""
    idx: torch.Tensor     # (B*M, k) global reference rows
    weight: torch.Tensor  # (B*M, k), fp32

    def __call__(self, feat):
        return ops.interpolate(feat, self.idx, self.weight.to(feat.dtype))


def global_rows(idx, n):
    """Local indices (B, M, k) into clouds of n points -> global rows (B*M, k) of the flattening."""
    batch, m, k = idx.shape
    base = torch.arange(batch, device=idx.device).view(batch, 1, 1) * n
    return (idx + base).view(batch * m, k)


def knn_rows(query_xyz, ref_xyz, k):
    """k nearest reference points (self included) of every query point as global rows (B*M, k').
    k' = min(k, N): a cloud smaller than k contributes all its points, so no slot is ever empty."""
    k = min(k, ref_xyz.shape[1])
    return ops.knn_dense_rows(query_xyz, ref_xyz, k)


def neighbourhood(query_xyz, ref_xyz, rows):
    """Normalised offsets for neighbour rows (B*M, k) of `ref_xyz` around each query point."""
    rel = ref_xyz.reshape(-1, 3)[rows] - query_xyz.reshape(-1, 1, 3)
    radius = torch.linalg.vector_norm(rel, dim=-1).amax(-1, keepdim=True)
    return Neighbourhood(rows, rel / radius.clamp_min(_RADIUS_EPS).unsqueeze(-1))


def interpolation(query_xyz, ref_xyz, k=3):
    rows, dist2 = knn_rows(query_xyz, ref_xyz, k)
    return Interpolation(rows, ops.inverse_distance_weights(dist2))


_MAX_NEIGHBOUR_MAX_SLOTS = 64  # the model's neighbourhoods have 9 or 16 (20 in the DGCNN ablation)


def max_over_neighbours(x, relu=False):
    """max over dim 1 of (m, k, C) rows, through relu when asked (max_j relu(h_j) = relu(max_j h_j),
    k times fewer values). With a gradient to compute, torch.max's backward: that scatters the
    gradient to one maximum per output, where amax's compares x with the result, counts ties and
    scales, several passes over x (the (m, k, c) rows of a PN-conv). They differ only at exact ties,
    which here come from duplicate points (identical rows, so the parameters' gradients agree) or from
    zeros whose ReLU passes no gradient either way. Without one, `ops.neighbour_max`: one read of x
    with the relu in the same pass (on an H200, 0.53 against amax's 0.96 ms for 89 600 x 9 x 1024 bf16).
    Its thread per output walks all k slots, so a max over many (a DGCNN patch's 700 points) stays amax,
    which splits the walk."""
    if torch.is_grad_enabled() and x.requires_grad:
        out = x.max(1).values
    elif x.shape[1] > _MAX_NEIGHBOUR_MAX_SLOTS:
        out = x.amax(1)
    else:
        return ops.neighbour_max(x, relu)
    return F.relu(out) if relu else out


def fold_batchnorm(weight, bias, bn):
    """Weight and bias of Linear followed by an eval-mode BatchNorm as one Linear: inference then
    skips a full pass over the activations for every BatchNorm."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return weight * scale.unsqueeze(1), (bias - bn.running_mean) * scale + bn.bias


def compute_dtype(x):
    """The dtype products on x run in: autocast's where it is on, else x's own."""
    if torch.is_autocast_enabled(x.device.type):
        return torch.get_autocast_dtype(x.device.type)
    return x.dtype


# module -> {(dtype, device): (key, sources, weights)}: outside the modules, so copies, pickles and
# DataParallel replicas of a model never share or carry them.
_KEPT = weakref.WeakKeyDictionary()


def eval_weights(owner, dtype, make):
    """make(): the eval-mode weights of module `owner` (BatchNorms folded in), returned cast to dtype.
    Without autograd they are kept, one set per dtype and device, while the module's parameters and
    buffers are unchanged (same storage, same version counter), so a forward does not fold and cast
    them again: ~8 small kernels a layer, ~300 a batch of patches. The sources are held with the set,
    so a replaced parameter's address cannot come back for another tensor and pass for unchanged.
    Writes through `.data` bypass version counters: after those, `drop_eval_weights(model)`. With
    autograd they are made every time, so gradients reach the parameters. A CUDA graph reads the
    kept tensors: `kept_eval_weights`."""
    sources = list(owner.parameters()) + list(owner.buffers())
    if torch.is_grad_enabled() or torch.compiler.is_compiling() or any(t.is_inference() for t in sources):
        return tuple(t.to(dtype) for t in make())
    key = tuple((t.data_ptr(), t._version) for t in sources)
    kept = _KEPT.setdefault(owner, {})
    slot = (dtype, sources[0].device if sources else None)
    entry = kept.get(slot)
    if entry is not None and entry[0] == key:
        return entry[2]
    weights = tuple(t.to(dtype).contiguous() for t in make())
    # Made inside a CUDA graph capture, they would hold values only during replays: not kept.
    if not (sources and sources[0].is_cuda and torch.cuda.is_current_stream_capturing()):
        kept[slot] = (key, sources, weights)
    return weights


def kept_eval_weights(model):
    """Every tensor that `eval_weights` keeps for the modules of `model`: a CUDA graph that read them
    holds these references, so their memory outlives a later replacement (e.g. after an in-place
    change of a parameter) for as long as the graph exists."""
    return [t for m in model.modules() for *_, weights in _KEPT.get(m, {}).values() for t in weights]


def drop_eval_weights(model):
    """Forget the kept eval weights of every module of `model` (the next eval forward folds again)."""
    for m in model.modules():
        _KEPT.pop(m, None)


def linear_relu(x, weight, bias):
    """relu(x @ weight.T + bias) for x (n, C_in) in weight's dtype, with the bias and relu applied by
    the matrix product's epilogue on CUDA (cuBLASLt) rather than by a pass of their own (that fused
    product has no derivative: with autograd on, the two steps)."""
    x = x.to(weight.dtype)
    if torch.is_grad_enabled():
        return F.relu(F.linear(x, weight, bias))
    return torch._addmm_activation(bias, x, weight.t())


def lbr_eval(owner, x, linear, bn, negative_slope=0.0):
    """Linear -> BatchNorm1d (running statistics) -> ReLU / LeakyReLU on rows x, the BatchNorm folded
    into the Linear (weights kept on `owner`, see `eval_weights`)."""
    weight, bias = eval_weights(owner, compute_dtype(x), lambda: fold_batchnorm(linear.weight, linear.bias, bn))
    if negative_slope:
        return F.leaky_relu(F.linear(x.to(weight.dtype), weight, bias), negative_slope, inplace=True)
    return linear_relu(x, weight, bias)


def concat_at_dense_rows(scales):
    """Scales [(features, Interpolation onto the dense rows, or None where they are dense)] side by
    side at the dense rows, in the first one's dtype: the input of an LBR over several scales."""
    dense = [s if interp is None else interp(s) for s, interp in scales]
    return torch.cat([s.to(dense[0].dtype) for s in dense], dim=1)


def folded_by_scale(lbrs, channels):
    """LBRs that read the same concatenated input, folded (`eval_weights`' make): their weights stacked
    by output rows and split into each scale's columns, then their stacked bias."""
    folded = [fold_batchnorm(lbr.linear.weight, lbr.linear.bias, lbr.bn) for lbr in lbrs]
    weight = torch.cat([w for w, _ in folded])
    return (*weight.split(tuple(channels), dim=1), torch.cat([b for _, b in folded]))


def lbr_of_scales_eval(scales, blocks, bias):
    """relu(W concat_at_dense_rows(scales) + b), W split into each scale's column block, without the
    concatenation. The 3-NN weights sum to 1, so interp(c) W_c^T = interp(c W_c^T): a coarse scale's
    share is multiplied on its own rows (fewer) before it is interpolated, with the bias riding on the
    first one. Several coarse scales go through one interpolation with their neighbours side by side
    (rows offset into their stacked products); the dense scales add their shares in `addmm`s."""
    dtype = blocks[0].dtype
    parts = [(s.to(dtype), w, interp) for (s, interp), w in zip(scales, blocks)]
    coarse = [(s, w, interp) for s, w, interp in parts if interp is not None]
    out = None
    if len(coarse) == 1:  # nothing to stack: its own interpolation
        s, w, interp = coarse[0]
        out = interp(F.linear(s, w, bias))
    elif coarse:
        stacked = torch.cat([F.linear(s, w, bias if i == 0 else None) for i, (s, w, _) in enumerate(coarse)])
        # knn_rows leaves no slot empty, so every offset index is a row of the stack
        offsets = itertools.accumulate([0] + [s.shape[0] for s, _, _ in coarse[:-1]])
        idx = torch.cat([interp.idx + o for (_, _, interp), o in zip(coarse, offsets)], dim=1)
        weight = torch.cat([interp.weight for _, _, interp in coarse], dim=1)
        out = ops.interpolate(stacked, idx, weight.to(dtype))
    for s, w, interp in parts:
        if interp is None:
            out = F.linear(s, w, bias) if out is None else torch.addmm(out, s, w.t())
    return out.relu_()


class LBR(nn.Module):
    """Linear -> BatchNorm1d -> ReLU (leaky when negative_slope > 0) on (..., C) features, the
    BatchNorm taken over all leading entries."""

    def __init__(self, c_in, c_out, negative_slope=0.0):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out)
        self.bn = nn.BatchNorm1d(c_out)
        self.negative_slope = negative_slope

    def forward(self, x):
        lead = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        if not self.training:
            return lbr_eval(self, x, self.linear, self.bn, self.negative_slope).view(*lead, -1)
        y = self.bn(self.linear(x))
        y = F.leaky_relu(y, self.negative_slope, inplace=True) if self.negative_slope else F.relu(y, inplace=True)
        return y.view(*lead, -1)


class PNConv(nn.Module):
    """PN-conv: max over neighbours j of two Linear+BN+ReLU layers on [ô_ij, x_j].

    The first Linear is hoisted: W [ô; x_j] + b = W_o ô + (W_f x + b)_j, so the C_in-wide product
    runs once per point and `gather_offset_linear` builds the per-neighbour rows. The parameter
    stays one nn.Linear(3 + c_in, c_out) (offset columns first) as in the plain layer."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.first = nn.Linear(3 + c_in, c_out)
        self.bn1 = nn.BatchNorm1d(c_out)
        self.second = nn.Linear(c_out, c_out)
        self.bn2 = nn.BatchNorm1d(c_out)

    def forward(self, x, nb):
        """x: (n, c_in) rows that nb.idx points into, or None for the offsets-only first layer."""
        if self.training:
            w_offset, w_feature, bias = self.first.weight[:, :3], self.first.weight[:, 3:], self.first.bias
            second = None
        else:  # both layers folded with their BatchNorms, in the dtype the products run in
            like = nb.offset if x is None else x
            w_offset, w_feature, bias, *second = eval_weights(self, compute_dtype(like), self._folded)
        g = None if x is None else F.linear(x, w_feature, bias)  # the hoisted product, once per point
        step = max(1, _CPU_CHUNK_VALUES // max(1, nb.idx.shape[1] * bias.shape[0]))
        if self.training or nb.idx.device.type != "cpu" or nb.idx.shape[0] <= step:
            return self._pool(g, nb, w_offset, bias, second)
        # On the CPU the (m, k, c) rows of a whole batch are ~1 GB at the MSEC stream's width: made
        # and reduced a few hundred centres at a time they stay in cache (several times faster).
        return torch.cat([self._pool(g, Neighbourhood(nb.idx[i:i + step], nb.offset[i:i + step]), w_offset, bias, second)
                          for i in range(0, nb.idx.shape[0], step)])

    def _folded(self):
        weight, bias = fold_batchnorm(self.first.weight, self.first.bias, self.bn1)
        return (weight[:, :3], weight[:, 3:], bias, *fold_batchnorm(self.second.weight, self.second.bias, self.bn2))

    def _pool(self, g, nb, w_offset, bias, second):
        """max_j of the two layers, given g = W_f x + b per point (None for the offsets-only layer)
        and `second` = the folded eval-mode second layer (None in training). In eval mode the first
        layer's ReLU is applied where its rows are made (its BatchNorm is folded in)."""
        m, k = nb.idx.shape
        if g is None:
            rows = nb.offset.reshape(m * k, 3)
            h = F.linear(rows, w_offset, bias) if second is None else linear_relu(rows, w_offset, bias)
        else:
            h = ops.gather_offset_linear(g, nb.idx, nb.offset.to(g.dtype), w_offset.to(g.dtype), relu=second is not None)
        c = bias.shape[0]
        h = h.reshape(m * k, c)
        if second is None:
            h = self.bn2(self.second(F.relu(self.bn1(h), inplace=True)))
        else:
            h = F.linear(h.to(second[0].dtype), *second)
        return max_over_neighbours(h.view(m, k, c), relu=True)


class ResidualBlock(nn.Module):
    """x + LBR(c/r -> c)(PN-conv(c/r -> c/r)(LBR(c -> c/r)(x))), no activation after the add."""

    def __init__(self, channels, bottleneck_ratio):
        super().__init__()
        mid = channels // bottleneck_ratio
        self.reduce = LBR(channels, mid)
        self.conv = PNConv(mid, mid)
        self.expand = LBR(mid, channels)

    def forward(self, x, nb):
        return x + self.expand(self.conv(self.reduce(x), nb))


class Downsample(nn.Module):
    """Max-pool [ô, x_j] over each sampled point's neighbours among the dense points, then LBR.
    The feature part of the max is `gather_max`; the 3 offset channels are pooled directly."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.lbr = LBR(3 + c_in, c_out)

    def forward(self, x, nb):
        pooled = torch.cat([max_over_neighbours(nb.offset).to(x.dtype), ops.gather_max(x, nb.idx)], dim=1)
        return self.lbr(pooled)


class Upsample(nn.Module):
    """U-Net decoder step: LBR([skip, interpolated coarse features]).

    In eval mode the coarse columns' product runs before the interpolation, on the coarse rows (half
    as many or fewer; `lbr_of_scales_eval`). That skips the concatenation and a third or more of the
    product, and interpolates c_out channels instead of c_coarse (never more here)."""

    def __init__(self, c_coarse, c_skip, c_out):
        super().__init__()
        self.lbr = LBR(c_skip + c_coarse, c_out)
        self.scale_channels = (c_skip, c_coarse)

    def forward(self, coarse, skip, interp):
        scales = [(skip, None), (coarse, interp)]
        if self.training:
            return self.lbr(concat_at_dense_rows(scales))
        *blocks, bias = eval_weights(self, compute_dtype(skip), self._folded)
        return lbr_of_scales_eval(scales, blocks, bias)

    def _folded(self):
        return folded_by_scale([self.lbr], self.scale_channels)


class EdgeConv(nn.Module):
    """DGCNN's EdgeConv: max over neighbours j of LeakyReLU(BN(W [x_i, x_j - x_i] + b)).
    Hoisted like PN-conv: W [x_i; x_j - x_i] = (W_a - W_b) x_i + (W_b x)_j, one product per point."""

    def __init__(self, c_in, c_out, negative_slope=0.2):
        super().__init__()
        self.linear = nn.Linear(2 * c_in, c_out)
        self.bn = nn.BatchNorm1d(c_out)
        self.negative_slope = negative_slope

    def forward(self, x, rows):
        c_in = x.shape[1]
        w_centre, w_diff = self.linear.weight[:, :c_in], self.linear.weight[:, c_in:]
        centre = F.linear(x, w_centre - w_diff, self.linear.bias)
        h = F.linear(x, w_diff)[rows] + centre.unsqueeze(1)
        m, k, c = h.shape
        h = F.leaky_relu(self.bn(h.reshape(m * k, c)), self.negative_slope)
        return max_over_neighbours(h.view(m, k, c))


def feature_knn_rows(x, batch, k):
    """k nearest rows in feature space within each cloud (DGCNN's dynamic graph), self included,
    as global rows (B*N, k). Dense pairwise distances: the point ops are 3-D only."""
    n = x.shape[0] // batch
    k = min(k, n)
    with torch.no_grad():
        f = x.detach().float().view(batch, n, -1)
        sq = (f * f).sum(-1)
        dist = sq.unsqueeze(2) + sq.unsqueeze(1) - 2.0 * f @ f.transpose(1, 2)
        idx = dist.topk(k, dim=-1, largest=False).indices
    return global_rows(idx, n)


# ---- MSEC stream (MSECNET.md §3) ----

def fusion_products_before_interpolation(x):
    """Whether MultiScaleFusion in eval mode on x's device multiplies each coarse scale on its own rows
    before interpolating it (`lbr_of_scales_eval`) rather than running φ and the residual's LBR on the
    concatenated scales. On the CPU the products' flops dominate and it saves a quarter of them. On
    CUDA the bytes moved do: interpolating and adding the 2·d-wide products took 4.5 ms more of a
    d1024 call than concatenating 960 channels for two products with their ReLU in the epilogue
    (H100, 2026-12-21). (Upsample interpolates fewer channels when hoisted, and is on both.)"""
    return x.device.type == "cpu"


class MultiScaleFusion(nn.Module):
    """f^ms = residual + β(α(φ(f))): φ = LBR(c_in -> d), α = PN-conv(d -> d) over the msec
    neighbourhood (space transformation), β = 3 x LBR(d -> d) (channel transformation). The
    residual is a separate LBR(c_in -> d) of the input ("separate", the authors' implementation)
    or φ's output ("fused", the paper's Eq. 4).

    f is the concatenation of the scales at the dense rows: forward takes the scales as
    [(features, Interpolation onto the dense rows, or None where they are dense)], in the order of
    `scale_channels`. In eval mode on the CPU f is never built: φ and the residual's LBR share one
    product whose columns split by scale, each coarse scale's share on its own rows
    (`lbr_of_scales_eval`, `fusion_products_before_interpolation`). For the PointNet++ scales (64 +
    128 + 256 + 512 channels at 1, 1/2, 1/4, 1/8 of the rows) that is a quarter of the product."""

    def __init__(self, scale_channels, d, space=True, channel=True, residual="separate"):
        super().__init__()
        self.scale_channels = tuple(scale_channels)
        c_in = sum(self.scale_channels)
        self.phi = LBR(c_in, d)
        self.alpha = PNConv(d, d) if space else None
        self.beta = nn.Sequential(LBR(d, d), LBR(d, d), LBR(d, d)) if channel else None
        self.align = LBR(c_in, d) if residual == "separate" else None

    def forward(self, scales, nb):
        if self.training or not fusion_products_before_interpolation(scales[0][0]):
            f = concat_at_dense_rows(scales)
            fused = self.phi(f)
            residual = self.align(f) if self.align is not None else fused
        else:
            fused, residual = self._entry_eval(scales)
        h = fused
        if self.alpha is not None:
            h = self.alpha(h, nb)
        if self.beta is not None:
            h = self.beta(h)
        return residual + h

    def _entry_eval(self, scales):
        """φ(f) and the residual (φ's output again for "fused") without the concatenation f."""
        *blocks, bias = eval_weights(self, compute_dtype(scales[0][0]), self._folded)
        out = lbr_of_scales_eval(scales, blocks, bias)
        d = self.phi.linear.out_features
        return out[:, :d], (out[:, d:] if self.align is not None else out)

    def _folded(self):
        return folded_by_scale([lbr for lbr in (self.phi, self.align) if lbr is not None], self.scale_channels)


class AdaptiveLaplacian(nn.Module):
    """e = φ(mean_j ReLU(u_j - u_i)), u = θ(f): θ acts before the difference (θ is linear), so it
    is one dense product and the neighbour part is the fused `edge_relu_mean`."""

    def __init__(self, d):
        super().__init__()
        self.theta = nn.Linear(d, d)
        self.varphi = LBR(d, d)

    def forward(self, f, rows):
        return self.varphi(ops.edge_relu_mean(self.theta(f), rows))


class RawLaplacian(nn.Module):
    """Ablation "w/o adaptability": the umbrella operator mean_j (f_j - f_i), no parameters."""

    def forward(self, f, rows):
        weight = torch.full(rows.shape, 1.0 / rows.shape[1], dtype=f.dtype, device=f.device)
        return ops.interpolate(f, rows, weight) - f


class EdgeConditioning(nn.Module):
    """f^cond = f^b + γ([f^b, e]) ("full"); γ(e) only inside ("no_condition", Table 2 "w/o
    conditioning"); or γ(e) alone with no f^b anywhere ("edge_only")."""

    def __init__(self, d_backbone, d_edge, mode="full"):
        super().__init__()
        self.mode = mode
        self.gamma = LBR(d_edge + (d_backbone if mode == "full" else 0), d_backbone)

    def forward(self, fb, e):
        if self.mode == "edge_only":
            return self.gamma(e)
        inside = torch.cat([fb, e.to(fb.dtype)], dim=1) if self.mode == "full" else e
        return fb + self.gamma(inside)

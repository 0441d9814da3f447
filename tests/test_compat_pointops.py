"""msecnet.compat.pointops against a straightforward per-cloud torch implementation of the
pointops calls, on a small Point-Transformer-style block over a packed batch of 3 clouds of
different sizes; plus the quirks the drop-in reproduces (int32 outputs, short-segment fill)."""
import contextlib

import pytest
import torch

import msecnet.ops as mops
from msecnet.compat import pointops
from msecnet.ops._checks import segment_offsets

SIZES, SAMPLES, NSAMPLE, C = (40, 25, 13), (20, 12, 6), 16, 5


def _search_backend(device):
    """fps/knn on the native kernels once they are built for this device, else on the references."""
    native = all(torch._C._dispatch_has_kernel_for_dispatch_key(f"msecnet::{op}", device.type.upper())
                 for op in ("fps", "knn"))
    return contextlib.nullcontext() if native else mops.use_backend("reference")


def _knn_plain(k, xyz, new_xyz, offset, new_offset):
    """Per cloud: Euclidean distances, stable ascending sort, pointops' fill for short clouds."""
    idx, dist = [], []
    for b in range(len(offset)):
        r0, r1 = (0 if b == 0 else int(offset[b - 1])), int(offset[b])
        q0, q1 = (0 if b == 0 else int(new_offset[b - 1])), int(new_offset[b])
        d = torch.cdist(new_xyz[q0:q1].double(), xyz[r0:r1].double())
        val, order = d.sort(dim=1, stable=True)
        fill = max(0, k - (r1 - r0))
        idx.append(torch.cat([order[:, :k] + r0, torch.full((q1 - q0, fill), r0, device=order.device)], 1))
        dist.append(torch.cat([val[:, :k], torch.full((q1 - q0, fill), 1e5, dtype=torch.float64, device=val.device)], 1))
    return torch.cat(idx), torch.cat(dist)


def _block(ops, xyz, feat, offset, new_offset, mlp, knn):
    """FPS down, group [dxyz, feat] of 16-NN, MLP, max over neighbours, interpolate back up."""
    idx = ops["fps"](xyz, offset, new_offset)
    new_xyz = xyz[idx.long()]
    nbr = knn(NSAMPLE, xyz, new_xyz, offset, new_offset)[0]
    grouped = ops["group"](NSAMPLE, xyz, new_xyz, feat, nbr, offset, new_offset)
    pooled = mlp(grouped).amax(1)
    return ops["interp"](new_xyz, xyz, pooled, new_offset, offset)


def _plain_group(nsample, xyz, new_xyz, feat, idx, offset, new_offset):
    idx = idx.long()
    return torch.cat([xyz[idx] - new_xyz.unsqueeze(1), feat[idx]], -1)


def _plain_interp(xyz, new_xyz, feat, offset, new_offset, k=3):
    idx, dist = _knn_plain(k, xyz, new_xyz, offset, new_offset)
    w = 1.0 / (dist + 1e-8)
    w = (w / w.sum(1, keepdim=True)).to(feat.dtype)
    return (feat[idx] * w.unsqueeze(-1)).sum(1)


def _plain_fps(xyz, offset, new_offset):
    return mops.fps_reference(xyz.cpu(), offset.cpu(), new_offset.cpu()).to(xyz.device)


def test_point_transformer_block_matches_plain_torch(device, seed):
    xyz = torch.rand(sum(SIZES), 3, device=device)
    feat = torch.randn(sum(SIZES), C, device=device)
    offset, new_offset = segment_offsets(SIZES, device), segment_offsets(SAMPLES, device)
    mlp = torch.nn.Sequential(torch.nn.Linear(3 + C, 8), torch.nn.ReLU()).to(device)
    ours = {"fps": pointops.furthestsampling, "group": pointops.queryandgroup, "interp": pointops.interpolation}
    plain = {"fps": _plain_fps, "group": _plain_group, "interp": _plain_interp}
    f1 = feat.clone().requires_grad_()
    f2 = feat.clone().requires_grad_()
    with _search_backend(device):
        out = _block(ours, xyz, f1, offset, new_offset, mlp, pointops.knnquery)
    expected = _block(plain, xyz, f2, offset, new_offset, mlp,
                      lambda *a: [t.to(device) for t in _knn_plain(*a)])
    assert out.shape == (sum(SIZES), 8)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.autograd.grad(out.sum(), f1)[0], torch.autograd.grad(expected.sum(), f2)[0],
                               rtol=1e-5, atol=1e-5)


def test_quirks_int32_and_short_segment_fill(device, seed):
    xyz = torch.rand(sum(SIZES), 3, device=device)
    offset = segment_offsets(SIZES, device)
    with _search_backend(device):
        idx = pointops.furthestsampling(xyz, offset, segment_offsets(SAMPLES, device))
        assert idx.dtype == torch.int32
        assert idx[0] == 0 and idx[SAMPLES[0]] == SIZES[0]  # each segment starts at its first point
        nbr, dist = pointops.knnquery(NSAMPLE, xyz, None, offset, offset)
        nbr_cls, _ = pointops.KNNQuery.apply(NSAMPLE, xyz, xyz, offset, offset)
    assert nbr.dtype == torch.int32 and torch.equal(nbr, nbr_cls)
    ref_idx, ref_dist = _knn_plain(NSAMPLE, xyz.cpu(), xyz.cpu(), offset.cpu(), offset.cpu())
    assert torch.equal(nbr.long().cpu(), ref_idx)
    torch.testing.assert_close(dist.double().cpu(), ref_dist, rtol=1e-5, atol=1e-6)
    last = SIZES[0] + SIZES[1]  # the 13-point cloud: slots 13..15 hold its first row and sqrt(1e10)
    assert (nbr[last:, SIZES[2]:] == last).all()
    assert torch.allclose(dist[last:, SIZES[2]:].double().cpu(), torch.tensor(1e5, dtype=torch.float64))
    assert torch.equal(nbr[:, 0].long(), torch.arange(sum(SIZES), device=device))  # self first


def test_grouping_without_xyz_and_backward(device, seed):
    xyz = torch.rand(sum(SIZES), 3, device=device)
    feat = torch.randn(sum(SIZES), C, device=device, dtype=torch.float64, requires_grad=True)
    offset = segment_offsets(SIZES, device)
    with _search_backend(device):
        grouped = pointops.queryandgroup(4, xyz, xyz, feat, None, offset, offset, use_xyz=False)
        nbr, _ = pointops.knnquery(4, xyz, xyz, offset, offset)
    torch.testing.assert_close(grouped, feat[nbr.long()])
    torch.testing.assert_close(pointops.grouping(feat, nbr), grouped)
    assert torch.autograd.gradcheck(lambda f: pointops.grouping(f, nbr), (feat,))


def test_offsets_that_int_would_change_are_refused():
    xyz = torch.rand(10, 3)
    with pytest.raises(TypeError, match="must hold integers"):
        pointops.furthestsampling(xyz, torch.tensor([4.9, 10.0]), torch.tensor([2, 5], dtype=torch.int32))
    with pytest.raises(ValueError, match="past 2\\*\\*31 - 1"):
        pointops.furthestsampling(xyz, torch.tensor([4, 10 + 2**32]), torch.tensor([2, 5]))
    idx, _ = pointops.knnquery(3, xyz, None, torch.tensor([4, 10]), torch.tensor([4, 10]))  # int64 is fine
    assert idx.shape == (10, 3)

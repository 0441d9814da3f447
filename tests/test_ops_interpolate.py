"""The weighted gather `interpolate` (3-NN interpolation) against its reference: values, gradients in
feat and weight, determinism, CUDA vs CPU, opcheck and errors; and the 3-NN helpers built on it."""
import pytest
import torch

import msecnet.ops as mops
from test_ops_aggregate import HALF_TOL, SHAPES, TOL, assert_close_scaled, random_index


def _inputs(n, m, C, k, dtype, device):
    weight = torch.rand(m, k, dtype=dtype, device=device)
    return torch.randn(n, C, dtype=dtype, device=device), random_index(n, m, k, device), weight


def _grads(fn, feat, idx, weight, grad_out):
    f = feat.detach().clone().requires_grad_()
    w = weight.detach().clone().requires_grad_()
    out = fn(f, idx, w)
    return out, torch.autograd.grad(out, (f, w), grad_out)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", SHAPES + [(0, 5, 4, 3), (6, 0, 4, 3), (6, 5, 0, 3), (6, 5, 4, 0)])
def test_matches_reference(shape, dtype, device, seed):
    feat, idx, weight = _inputs(*shape, dtype, device)
    grad_out = torch.randn(shape[1], shape[2], dtype=dtype, device=device)
    out, grads = _grads(mops.interpolate, feat, idx, weight, grad_out)
    expected, ref_grads = _grads(mops.interpolate_reference, feat, idx, weight, grad_out)
    torch.testing.assert_close(out, expected, **TOL[dtype])
    for g, r in zip(grads, ref_grads):
        assert_close_scaled(g, r, **TOL[dtype])


def test_gradcheck_float64(device, seed):
    feat, idx, weight = _inputs(9, 13, 5, 3, torch.float64, device)
    assert torch.autograd.gradcheck(lambda f, w: mops.interpolate(f, idx, w),
                                    (feat.requires_grad_(), weight.requires_grad_()))


def test_backward_is_deterministic(device, seed):
    feat, _, weight = _inputs(400, 2000, 67, 3, torch.float32, device)
    idx = torch.randint(0, 20, (2000, 3), device=device)  # heavy fan-in
    grad_out = torch.randn(2000, 67, device=device)
    first = _grads(mops.interpolate, feat, idx, weight, grad_out)[1]
    second = _grads(mops.interpolate, feat, idx, weight, grad_out)[1]
    assert all(torch.equal(a, b) for a, b in zip(first, second))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_cuda_matches_cpu(dtype, seed):
    if not (torch.cuda.is_available() and mops.has_cuda_kernels()):
        pytest.skip("needs CUDA kernels")
    for shape in [(350, 700, 512, 3), (87, 700, 67, 3), (20, 9, 5, 1)]:
        feat, idx, weight = [t.to(dtype).float() if t.is_floating_point() else t
                             for t in _inputs(*shape, torch.float32, "cpu")]
        grad_out = torch.randn(shape[1], shape[2]).to(dtype).float()
        out, grads = _grads(mops.interpolate, feat, idx, weight, grad_out)
        out_c, grads_c = _grads(mops.interpolate, feat.cuda().to(dtype), idx.cuda(), weight.cuda().to(dtype),
                                grad_out.cuda().to(dtype))
        assert out_c.dtype == dtype
        assert_close_scaled(out_c.float().cpu(), out, **HALF_TOL[dtype])
        for g_c, g in zip(grads_c, grads):
            assert_close_scaled(g_c.float().cpu(), g, **HALF_TOL[dtype])


def test_opcheck(device, seed):
    feat, idx, weight = _inputs(10, 7, 6, 3, torch.float32, device)
    torch.library.opcheck(torch.ops.msecnet.interpolate.default,
                          (feat.requires_grad_(), idx, weight.requires_grad_()))
    torch.library.opcheck(torch.ops.msecnet.interpolate_backward.default,
                          (torch.randn(7, 6, device=device), feat.detach(), idx, weight.detach()))


def test_inverse_distance_weights():
    dist2 = torch.tensor([[1.0, 4.0, float("inf")], [0.0, 1.0, 1.0]])
    w = mops.inverse_distance_weights(dist2)
    raw = 1.0 / (torch.tensor([[1.0, 2.0], [0.0, 1.0]]) + 1e-8)
    torch.testing.assert_close(w[0, :2], raw[0] / raw[0].sum())
    assert w[0, 2] == 0 and w[1, 0] > 0.999999  # a coincident point takes (almost) all the weight
    torch.testing.assert_close(w.sum(1), torch.ones(2))
    assert torch.equal(mops.inverse_distance_weights(torch.full((1, 3), float("inf"))), torch.zeros(1, 3))


def test_inverse_distance_weights_values_are_those_of_the_plain_formula():
    """The guard that gives a coincident point a zero gradient must change no weight: a NaN (or
    negative) distance mapped to weight 1e8 as if it were 0, turning a NaN row into a valid one."""
    inf, nan = float("inf"), float("nan")
    dist2 = torch.tensor([[0.0, 0.0, nan], [nan, 1.0, 4.0], [-1.0, 0.5, 2.0], [-0.0, 1.0, inf], [inf, inf, inf],
                          [1e-45, 0.0, 3.0], [0.25, 9.0, inf]])
    for dtype in (torch.float32, torch.float64, torch.float16, torch.bfloat16):
        d2 = dist2.to(dtype)
        w = 1.0 / (torch.sqrt(d2.float()) + 1e-8)
        total = w.sum(-1, keepdim=True)
        want = torch.where(total > 0, w / total, 0.0).to(dtype)
        torch.testing.assert_close(mops.inverse_distance_weights(d2), want, rtol=0, atol=0, equal_nan=True)


def test_coordinate_gradients_are_finite_where_a_query_sits_on_a_reference_point(device, seed):
    """A dense point that was also sampled (distance 0) gave NaN coordinate gradients through sqrt."""
    ref = torch.rand(2, 9, 3, device=device)
    query = torch.cat([ref[:, :4], torch.rand(2, 13, 3, device=device)], 1)
    feat = torch.randn(2, 9, 5, device=device)
    grads = []
    for backend in ("native", "reference"):
        with mops.use_backend(backend):
            q, r = query.clone().requires_grad_(), ref.clone().requires_grad_()
            grads.append(torch.autograd.grad(mops.three_nn_interpolate(q, r, feat).square().sum(), (q, r)))
    for got, want in zip(*grads):
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, want)


def test_queries_of_an_empty_segment_get_zeros_on_both_backends(device):
    query, ref, feat = torch.rand(4, 3, device=device), torch.rand(3, 3, device=device), torch.rand(3, 2, device=device)
    qoff, roff = (torch.tensor(o, dtype=torch.int32, device=device) for o in ([2, 4], [3, 3]))
    out = mops.three_nn_interpolate_packed(query, qoff, ref, roff, feat)
    with mops.use_backend("reference"):
        want = mops.three_nn_interpolate_packed(query, qoff, ref, roff, feat)
    assert torch.equal(out[2:], torch.zeros(2, 2, device=device)) and torch.allclose(out, want)


def test_three_nn_interpolate_dense(device, seed):
    query, ref = torch.rand(2, 17, 3, device=device), torch.rand(2, 9, 3, device=device)
    feat = torch.randn(2, 9, 5, device=device)
    out = mops.three_nn_interpolate(query, ref, feat)  # our kNN and interpolation kernels
    with mops.use_backend("reference"):
        torch.testing.assert_close(mops.three_nn_interpolate(query, ref, feat), out)
    d = torch.cdist(query.double(), ref.double())
    dist, nn = d.topk(3, largest=False)
    w = 1.0 / (dist + 1e-8)
    w = w / w.sum(-1, keepdim=True)
    expected = (torch.gather(feat.double().unsqueeze(1).expand(-1, 17, -1, -1), 2,
                             nn.unsqueeze(-1).expand(-1, -1, -1, 5)) * w.unsqueeze(-1)).sum(2)
    torch.testing.assert_close(out.double(), expected, rtol=1e-5, atol=1e-5)


def test_errors_name_the_problem(device):
    feat = torch.randn(5, 4, device=device)
    idx = torch.zeros(3, 2, dtype=torch.int64, device=device)
    w = torch.ones(3, 2, device=device)
    with pytest.raises(ValueError, match=r"feat must be \(n, C\)"):
        mops.interpolate(feat[0], idx, w)
    with pytest.raises(ValueError, match=r"idx and weight must both be \(m, k\)"):
        mops.interpolate(feat, idx, w[:, :1])
    with pytest.raises(TypeError, match="must have the dtype of feat"):
        mops.interpolate(feat, idx, w.double())
    with pytest.raises(TypeError, match="int64"):
        mops.interpolate(feat, idx.int(), w)
    if device.type == "cpu":
        with pytest.raises(IndexError, match="valid rows are -1"):
            mops.interpolate(feat, idx - 2, w)
        with pytest.raises(RuntimeError, match=r"weight must have the shape of idx"):
            torch.ops.msecnet.interpolate(feat, idx, w[:2])
    else:
        with pytest.raises(ValueError, match="one device"):
            mops.interpolate(feat, idx.cpu(), w)
    query, ref = torch.rand(2, 4, 3, device=device), torch.rand(2, 5, 3, device=device)
    with pytest.raises(ValueError, match=r"feat must be \(B, N, C\) = \(2, 5, C\)"):
        mops.three_nn_interpolate(query, ref, torch.rand(1, 10, 2, device=device))  # reshapes to the same size
    qoff, roff = (torch.tensor([n], dtype=torch.int32, device=device) for n in (8, 10))
    with pytest.raises(ValueError, match="one row per ref_xyz row"):
        mops.three_nn_interpolate_packed(query.reshape(8, 3), qoff, ref.reshape(10, 3), roff, torch.rand(9, 2, device=device))


def test_kernel_index_error_without_rows():
    """An index into a tensor without rows used to be told that valid entries are "rows 0..-1"."""
    with pytest.raises(RuntimeError, match=r"idx holds indices in \[0, 0\] but there are no rows to index, so "
                                           r"every entry must be -1 \(none\)"):
        torch.ops.msecnet.interpolate(torch.zeros(0, 4), torch.zeros(1, 1, dtype=torch.int64), torch.ones(1, 1))
    with pytest.raises(RuntimeError, match=r"idx holds indices in \[-1, 9\] but valid entries are -1 \(none\) "
                                           r"or rows 0\.\.4"):
        torch.ops.msecnet.interpolate(torch.zeros(5, 4), torch.tensor([[-1, 9]]), torch.ones(1, 2))


def test_double_backward_raises():
    """The backward kernels are not differentiable: a second derivative must fail, not be None."""
    feat = torch.rand(3, 2, dtype=torch.float64, requires_grad=True)
    weight = torch.rand(1, 2, dtype=torch.float64, requires_grad=True)
    out = mops.interpolate(feat, torch.tensor([[0, 1]]), weight)
    grad_weight, = torch.autograd.grad(out.sum(), weight, create_graph=True)
    with pytest.raises(RuntimeError, match="no double backward"):
        torch.autograd.grad(grad_weight.sum(), feat)

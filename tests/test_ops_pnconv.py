"""pnconv_pool, the eval-mode PN-conv after its hoisted product, against its pure-PyTorch reference:
values on odd shapes (empty slots, duplicate rows, k = 1, C_out != C_in, several CPU chunks), NaN,
the differentiable steps that autograd takes, opcheck, torch.compile, errors, and on CUDA the fused
kernel at its tile edges against the CPU."""
import pytest
import torch

import msecnet.ops as mops
from test_ops_aggregate import HALF_TOL, TOL, assert_close_scaled, random_index

# (n source rows, m centres, k, C_in, C_out)
SHAPES = [(37, 23, 5, 13, 13), (50, 31, 1, 8, 3), (20, 40, 9, 6, 17), (16, 9, 16, 64, 64), (1, 4, 3, 2, 5)]


def pool_inputs(n, m, k, c_in, c_out, dtype, device, scale=1.0):
    """Inputs of the kind a PN-conv makes (slots of -1 and a repeated row from `random_index`)."""
    def rand(*shape):
        return torch.randn(*shape, dtype=dtype, device=device) * scale
    return (rand(n, c_in), random_index(n, m, k, device), rand(m, k, 3), rand(c_in, 3),
            rand(c_out, c_in) / max(1, c_in) ** 0.5, rand(c_out))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", SHAPES)
def test_matches_reference(shape, dtype, device, seed):
    args = pool_inputs(*shape, dtype, device)
    out = mops.pnconv_pool(*args)
    assert out.shape == (shape[1], shape[4]) and out.dtype == dtype
    torch.testing.assert_close(out, mops.pnconv_pool_reference(*args), **TOL[dtype])


def test_cpu_chunks_of_centres(seed):
    """2 000 centres x 9 x 64 channels are two chunks of the CPU kernel (1 820 centres, then 180)."""
    args = pool_inputs(700, 2000, 9, 64, 64, torch.float64, "cpu")
    torch.testing.assert_close(mops.pnconv_pool(*args), mops.pnconv_pool_reference(*args), **TOL[torch.float64])


def test_duplicates_empty_neighbourhoods_and_no_source_rows(device, seed):
    g, idx, offset, w_offset, weight, bias = pool_inputs(12, 10, 4, 8, 8, torch.float64, device)
    idx[3] = idx[3, 0]  # one row four times
    offset[3] = offset[3, 0]
    idx[5] = -1  # no neighbour: zero first-layer rows, so the output is relu(bias)
    out = mops.pnconv_pool(g, idx, offset, w_offset, weight, bias)
    torch.testing.assert_close(out, mops.pnconv_pool_reference(g, idx, offset, w_offset, weight, bias))
    torch.testing.assert_close(out[5], torch.relu(bias))
    empty = mops.pnconv_pool(g[:0], torch.full((3, 2), -1, device=device), offset[:3, :2], w_offset, weight, bias)
    torch.testing.assert_close(empty, torch.relu(bias).expand(3, -1))
    assert mops.pnconv_pool(g, idx[:0], offset[:0], w_offset, weight, bias).shape == (0, 8)


def test_nan_propagates(device):
    g, idx, offset, w_offset, weight, bias = pool_inputs(6, 4, 3, 8, 5, torch.float32, device)
    idx[:] = torch.tensor([[0, 1, 2], [3, 4, 5], [1, 2, 3], [4, 5, 0]], device=device)
    g[4, 2] = float("nan")
    out = mops.pnconv_pool(g, idx, offset, w_offset, weight, bias)
    assert out[1].isnan().all() and out[3].isnan().all()  # channel 2 feeds every output
    assert not out[[0, 2]].isnan().any()


def test_autograd_takes_the_differentiable_steps(device, seed):
    args = pool_inputs(15, 11, 4, 5, 6, torch.float64, device)
    leaves = [a.requires_grad_() if a.is_floating_point() else a for a in args]
    assert torch.autograd.gradcheck(mops.pnconv_pool, leaves)
    grads = torch.autograd.grad(mops.pnconv_pool(*leaves).sum(), [a for a in leaves if a.requires_grad])
    expected = torch.autograd.grad(mops.pnconv_pool_reference(*leaves).sum(), [a for a in leaves if a.requires_grad])
    for got, want in zip(grads, expected):
        torch.testing.assert_close(got, want)


def test_opcheck(device, seed):
    torch.library.opcheck(torch.ops.msecnet.pnconv_pool.default, pool_inputs(10, 8, 3, 8, 16, torch.float32, device))


def test_torch_compile_fullgraph(device, seed):
    args = pool_inputs(20, 12, 5, 8, 8, torch.float32, device)
    compiled = torch.compile(lambda *a: mops.pnconv_pool(*a) * 2.0, fullgraph=True, backend="aot_eager")
    with torch.no_grad():
        torch.testing.assert_close(compiled(*args), mops.pnconv_pool(*args) * 2.0)


def test_errors_name_the_problem(device):
    g, idx, offset, w_offset, weight, bias = pool_inputs(5, 4, 3, 8, 6, torch.float32, device)
    with pytest.raises(ValueError, match="k >= 1"):
        mops.pnconv_pool(g, idx[:, :0], offset[:, :0], w_offset, weight, bias)
    with pytest.raises(ValueError, match=r"w_offset \(C_in, 3\)"):
        mops.pnconv_pool(g, idx, offset, w_offset[:, :2], weight, bias)
    with pytest.raises(ValueError, match=r"weight must be \(C_out, C_in = 8\)"):
        mops.pnconv_pool(g, idx, offset, w_offset, weight[:, :7], bias)
    with pytest.raises(ValueError, match=r"bias \(C_out,\)"):
        mops.pnconv_pool(g, idx, offset, w_offset, weight, bias[:5])
    with pytest.raises(TypeError, match="share a dtype"):
        mops.pnconv_pool(g, idx, offset, w_offset, weight.double(), bias)
    if device.type == "cpu":  # on CUDA the range is checked by a device-side assert
        with pytest.raises(IndexError, match="valid rows are -1"):
            mops.pnconv_pool(g, idx + 5, offset, w_offset, weight, bias)


def test_kernel_side_checks():
    g, idx, offset, w_offset, weight, bias = pool_inputs(5, 4, 3, 8, 6, torch.float32, "cpu")
    op = torch.ops.msecnet.pnconv_pool
    with pytest.raises(RuntimeError, match=r"w_offset must have shape \(C, 3\) = \(8, 3\)"):
        op(g, idx, offset, w_offset[:4], weight, bias)
    with pytest.raises(RuntimeError, match=r"weight must have shape \(C_out, C_in = 8\)"):
        op(g, idx, offset, w_offset, weight.t().contiguous(), bias)
    with pytest.raises(RuntimeError, match="bias has dtype Double but g has Float"):
        op(g, idx, offset, w_offset, weight, bias.double())
    with pytest.raises(RuntimeError, match="k >= 1"):
        op(g, idx[:, :0].contiguous(), offset[:, :0].contiguous(), w_offset, weight, bias)
    with pytest.raises(RuntimeError, match=r"idx holds indices in \[-1, 9\]"):
        op(g, torch.where(idx == idx.max(), 9, idx), offset, w_offset, weight, bias)


def _cuda():
    if not (torch.cuda.is_available() and mops.has_cuda_kernels()):
        pytest.skip("needs CUDA kernels")


# The fused kernel's edges: k = 9 (14 centres a tile, 126 of 128 rows), 16 (8), 128 (one), 129 and a
# misaligned g (the steps); C_in a multiple of 8 not of the 32/64-channel chunk; C_out past one
# column tile (64 / 128) and not a multiple of 16; m not a multiple of a tile's centres.
CUDA_CASES = [(700, 350, 9, 256, 256), (300, 203, 16, 64, 64), (90, 77, 9, 72, 200), (40, 37, 16, 16, 16),
              (200, 5, 128, 8, 130), (200, 3, 129, 32, 32), (64, 33, 1, 24, 65)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", CUDA_CASES)
def test_cuda_matches_cpu(shape, dtype, seed):
    _cuda()
    cpu_args = [a.to(dtype).float() if a.is_floating_point() else a
                for a in pool_inputs(*shape, torch.float32, "cpu", scale=0.5)]
    cuda_args = [a.cuda().to(dtype) if a.is_floating_point() else a.cuda() for a in cpu_args]
    expected = mops.pnconv_pool(*cpu_args)
    out = mops.pnconv_pool(*cuda_args)
    assert out.dtype == dtype
    assert_close_scaled(out.float().cpu(), expected, **HALF_TOL[dtype])


def test_cuda_misaligned_rows_take_the_steps(seed):
    _cuda()
    g, idx, offset, w_offset, weight, bias = pool_inputs(50, 20, 9, 64, 64, torch.bfloat16, "cuda")
    shifted = torch.empty(g.numel() + 1, dtype=g.dtype, device="cuda")[1:].view_as(g).copy_(g)
    torch.testing.assert_close(mops.pnconv_pool(shifted, idx, offset, w_offset, weight, bias),
                               mops.pnconv_pool(g, idx, offset, w_offset, weight, bias), rtol=0, atol=2e-2)

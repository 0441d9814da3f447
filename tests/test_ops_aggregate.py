"""The fused neighbour aggregations (edge_relu_mean, gather_max, gather_offset_linear, neighbour_max)
against their pure-PyTorch references: values, gradients (gradcheck in float64, equality with the
references' autograd), determinism, CUDA vs CPU, opcheck, torch.compile and the error messages.
The index helpers here are shared with test_ops_interpolate.py."""
import pytest
import torch

import msecnet.ops as mops

TOL = {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float64: dict(rtol=1e-10, atol=1e-10)}
# CUDA half/bfloat16 against the CPU float32 result on the same (rounded) inputs.
HALF_TOL = {torch.float32: dict(rtol=1e-5, atol=1e-5), torch.float16: dict(rtol=2e-3, atol=2e-3),
            torch.bfloat16: dict(rtol=1.6e-2, atol=1.6e-2)}
# (num source rows n, num neighbourhoods m, channels C, neighbours k): odd C, k = 1, m != n, C = 1024.
SHAPES = [(37, 37, 13, 5), (50, 23, 1, 1), (20, 31, 8, 9), (16, 16, 1024, 3), (9, 40, 6, 16)]


def assert_close_scaled(actual, expected, **tol):
    """assert_close relative to the largest |expected|: gradients and dot products are sums of many
    terms, whose rounding error grows with their size, not with each element's."""
    scale = max(1.0, float(expected.abs().max())) if expected.numel() else 1.0
    torch.testing.assert_close(actual / scale, expected / scale, **tol)


def random_index(n, m, k, device):
    """(m, k) int64 rows of [0, n) with -1 slots, one row without a valid neighbour and one row with
    a repeated index (when the sizes allow them)."""
    idx = torch.randint(0, max(n, 1), (m, k)) if n else torch.full((m, k), -1)
    idx[torch.rand(m, k) < 0.2] = -1
    if m >= 2:
        idx[0] = -1
        if n:
            idx[1] = torch.randint(0, n, ()).item()
    return idx.to(device)


def self_index(n, k, device):
    """A neighbourhood per row of the kind kNN makes: the row itself first, then random rows."""
    idx = random_index(n, n, k, device)
    if n > 2 and k > 0:
        idx[2:, 0] = torch.arange(2, n, device=device)
    return idx


def gather_max_values(x, idx):
    return mops.gather_max(x, idx)


# op name -> (public function, reference, input builder (n, m, C, k, dtype, device) -> args,
#             indices of differentiable args)
def _edge_inputs(n, m, C, k, dtype, device):
    return (torch.randn(n, C, dtype=dtype, device=device), self_index(n, k, device))


def _max_inputs(n, m, C, k, dtype, device):
    return (torch.randn(n, C, dtype=dtype, device=device), random_index(n, m, k, device))


def _gol_inputs(n, m, C, k, dtype, device):
    return (torch.randn(n, C, dtype=dtype, device=device), random_index(n, m, k, device),
            torch.randn(m, k, 3, dtype=dtype, device=device), torch.randn(C, 3, dtype=dtype, device=device))


def gather_offset_linear_relu(g, idx, offset, weight):
    return mops.gather_offset_linear(g, idx, offset, weight, relu=True)


def gather_offset_linear_relu_reference(g, idx, offset, weight):
    return mops.gather_offset_linear_reference(g, idx, offset, weight, relu=True)


OPS = {
    "edge_relu_mean": (mops.edge_relu_mean, mops.edge_relu_mean_reference, _edge_inputs, (0,)),
    "gather_max": (gather_max_values, mops.gather_max_reference, _max_inputs, (0,)),
    "gather_offset_linear": (mops.gather_offset_linear, mops.gather_offset_linear_reference, _gol_inputs, (0, 2, 3)),
    "gather_offset_linear_relu": (gather_offset_linear_relu, gather_offset_linear_relu_reference, _gol_inputs,
                                  (0, 2, 3)),
}


def _grads(fn, args, diff, grad_out):
    leaves = [a.detach().clone().requires_grad_(i in diff) if a.is_floating_point() else a for i, a in enumerate(args)]
    out = fn(*leaves)
    return out, torch.autograd.grad(out, [leaves[i] for i in diff], grad_out)


@pytest.mark.parametrize("name", sorted(OPS))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", SHAPES)
def test_forward_and_backward_match_reference(name, dtype, shape, device, seed):
    fn, ref, make, diff = OPS[name]
    n, m, C, k = shape
    if name == "edge_relu_mean":
        m = n
    args = make(n, m, C, k, dtype, device)
    out = fn(*args)
    expected = ref(*args)
    assert out.shape == expected.shape and out.dtype == dtype
    torch.testing.assert_close(out, expected, **TOL[dtype])
    grad_out = torch.randn_like(expected)
    _, grads = _grads(fn, args, diff, grad_out)
    _, ref_grads = _grads(ref, args, diff, grad_out)
    for g, r in zip(grads, ref_grads):
        assert_close_scaled(g, r, **TOL[dtype])


@pytest.mark.parametrize("name", sorted(OPS))
def test_empty_inputs(name, device):
    fn, ref, make, diff = OPS[name]
    for n, m, C, k in [(0, 0, 5, 3), (6, 0, 5, 3), (0, 4, 5, 2), (6, 6, 0, 3), (6, 6, 4, 0)]:
        if name == "edge_relu_mean":
            m = n
        args = make(n, m, C, k, torch.float32, device)
        out = fn(*args)
        torch.testing.assert_close(out, ref(*args))
        grads = _grads(fn, args, diff, torch.ones_like(out))[1]
        for g, r in zip(grads, _grads(ref, args, diff, torch.ones_like(out))[1]):
            torch.testing.assert_close(g, r)


@pytest.mark.parametrize("name", sorted(OPS))
def test_gradcheck_float64(name, device, seed):
    fn, _, make, diff = OPS[name]
    args = make(11, 11, 5, 4, torch.float64, device)
    if name == "gather_max":  # distinct values: no ties between different rows
        args = (torch.randperm(55, dtype=torch.float64, device=device).view(11, 5) / 7,) + args[1:]
    leaves = [a.requires_grad_(i in diff) if a.is_floating_point() else a for i, a in enumerate(args)]
    assert torch.autograd.gradcheck(fn, leaves)


@pytest.mark.parametrize("name", sorted(OPS))
def test_backward_is_deterministic(name, device, seed):
    fn, _, make, diff = OPS[name]
    args = make(300, 300, 67, 9, torch.float32, device)
    args = (args[0],) + (torch.randint(0, 30, args[1].shape, device=device),) + args[2:]  # heavy fan-in
    grad_out = torch.randn_like(fn(*args))
    first = _grads(fn, args, diff, grad_out)[1]
    second = _grads(fn, args, diff, grad_out)[1]
    for a, b in zip(first, second):
        assert torch.equal(a, b)


def test_gather_max_argmax_and_ties(device):
    x = torch.tensor([[1.0, 5.0], [3.0, 5.0], [2.0, -1.0]], device=device)
    idx = torch.tensor([[0, 1, 2], [-1, -1, -1], [2, 2, -1]], device=device)
    values, argmax = torch.ops.msecnet.gather_max(x, idx)
    torch.testing.assert_close(values, torch.tensor([[3.0, 5.0], [0.0, 0.0], [2.0, -1.0]], device=device))
    # the first slot wins a tie; -1 where no neighbour is valid
    assert argmax.tolist() == [[1, 0], [-1, -1], [2, 2]]
    # and takes the whole gradient, in the reference too (its amax used to split it among the tied rows)
    grads = []
    for backend in ("native", "reference"):
        leaf = x.clone().requires_grad_()
        with mops.use_backend(backend):
            mops.gather_max(leaf, idx).sum().backward()
        grads.append(leaf.grad)
    torch.testing.assert_close(grads[0], torch.tensor([[0.0, 1.0], [1.0, 0.0], [1.0, 1.0]], device=device))
    torch.testing.assert_close(grads[1], grads[0])


def test_gather_max_propagates_nan(device):
    x = torch.rand(6, 4, device=device)
    x[2, 1] = x[4, 1] = float("nan")
    idx = torch.tensor([[0, 2, 3, 4], [4, 5, -1, -1], [1, 5, 0, 3]], device=device)
    values, argmax = torch.ops.msecnet.gather_max(x, idx)
    want = mops.gather_max_reference(x, idx)
    assert torch.equal(values.isnan(), want.isnan()) and values.isnan().sum() == 2
    torch.testing.assert_close(values.nan_to_num(), want.nan_to_num())
    assert argmax[0, 1] == 2 and argmax[1, 1] == 4  # the first NaN slot is kept


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("name", sorted(OPS))
def test_cuda_matches_cpu(name, dtype, seed):
    if not (torch.cuda.is_available() and mops.has_cuda_kernels()):
        pytest.skip("needs CUDA kernels")
    fn, _, make, diff = OPS[name]
    for n, m, C, k in [(700, 350, 1024, 9), (101, 77, 67, 16), (33, 33, 5, 1)]:
        if name == "edge_relu_mean":
            m = n
        cpu_args = [a.to(dtype).float() if a.is_floating_point() else a
                    for a in make(n, m, C, k, torch.float32, "cpu")]
        cuda_args = [a.cuda().to(dtype) if a.is_floating_point() else a.cuda() for a in cpu_args]
        out_cpu, grads_cpu = _grads(fn, cpu_args, diff, torch.ones(1).expand(fn(*cpu_args).shape))
        out_cuda, grads_cuda = _grads(fn, cuda_args, diff, torch.ones(1, device="cuda", dtype=dtype).expand(
            out_cpu.shape))
        assert out_cuda.dtype == dtype
        torch.testing.assert_close(out_cuda.float().cpu(), out_cpu, **HALF_TOL[dtype])
        for g_cuda, g_cpu in zip(grads_cuda, grads_cpu):
            assert_close_scaled(g_cuda.float().cpu(), g_cpu, **HALF_TOL[dtype])
        if name == "gather_max" and dtype == torch.float32:
            assert torch.equal(torch.ops.msecnet.gather_max(*cuda_args)[1].cpu(),
                               torch.ops.msecnet.gather_max(*cpu_args)[1])


def test_opcheck(device, seed):
    u = torch.randn(12, 6, device=device, dtype=torch.float64)
    idx = self_index(12, 4, device)
    x, midx = torch.randn(10, 7, device=device), random_index(10, 8, 3, device)
    g, gidx, off, w = _gol_inputs(10, 8, 7, 3, torch.float32, device)
    argmax = torch.ops.msecnet.gather_max(x, midx)[1]
    cases = [
        (torch.ops.msecnet.edge_relu_mean.default, (u.requires_grad_(), idx, True)),
        (torch.ops.msecnet.edge_relu_mean.default, (u.detach(), idx, False)),
        (torch.ops.msecnet.edge_relu_mean_backward.default,
         (torch.randn_like(u), u.detach(), idx, torch.ops.msecnet.edge_relu_mean(u.detach(), idx, True)[1])),
        (torch.ops.msecnet.gather_max.default, (x.requires_grad_(), midx)),
        (torch.ops.msecnet.gather_max_backward.default, (torch.randn(8, 7, device=device), argmax, midx, 10)),
        (torch.ops.msecnet.gather_offset_linear.default, (g.requires_grad_(), gidx, off.requires_grad_(),
                                                          w.requires_grad_())),
        (torch.ops.msecnet.gather_offset_linear.default, (g, gidx, off, w, True)),
        (torch.ops.msecnet.gather_offset_linear_backward.default,
         (torch.randn(8, 3, 7, device=device), gidx, off.detach(), w.detach(), 10)),
    ]
    for op, args in cases:
        torch.library.opcheck(op, args)


def test_edge_relu_mean_counts_the_larger_neighbours_for_its_backward(device, seed):
    u = torch.randn(50, 7, device=device).round(decimals=1)  # ties: equal values are not larger
    idx = random_index(50, 50, 6, device)
    out, larger = torch.ops.msecnet.edge_relu_mean(u, idx, True)
    nb, valid = mops.aggregate._gather(u, idx)
    assert larger.dtype == torch.uint8 and torch.equal(larger.long(), ((nb > u.unsqueeze(1)) & valid).sum(1))
    assert torch.equal(out, torch.ops.msecnet.edge_relu_mean(u, idx)[0])  # counting changes nothing else
    assert torch.ops.msecnet.edge_relu_mean(u, idx)[1].shape == (0, 7)
    with pytest.raises(RuntimeError, match="count_larger=False, which keeps nothing"):
        torch.ops.msecnet.edge_relu_mean(u.requires_grad_(), idx)[0].sum().backward()


def test_edge_relu_mean_beyond_255_neighbours_differentiates_through_the_reference(device, seed):
    u = torch.randn(30, 4, device=device, dtype=torch.float64, requires_grad=True)
    idx = random_index(30, 30, 300, device)
    assert torch.autograd.gradcheck(mops.edge_relu_mean, (u, idx))
    with torch.no_grad():  # without autograd the kernel takes any k
        torch.testing.assert_close(mops.edge_relu_mean(u, idx), mops.edge_relu_mean_reference(u, idx))


def test_torch_compile_fullgraph(device, seed):
    u = torch.randn(40, 16, device=device, requires_grad=True)
    idx = self_index(40, 9, device)

    def laplacian_loss(u, idx):
        return (mops.edge_relu_mean(u * 2.0, idx) ** 2).sum()

    compiled = torch.compile(laplacian_loss, fullgraph=True, backend="aot_eager")
    loss = compiled(u, idx)
    (grad,) = torch.autograd.grad(loss, u)
    u2 = u.detach().clone().requires_grad_()
    (expected,) = torch.autograd.grad(laplacian_loss(u2, idx), u2)
    torch.testing.assert_close(loss, laplacian_loss(u2, idx))
    torch.testing.assert_close(grad, expected)


def test_errors_name_the_problem(device):
    x = torch.randn(5, 4, device=device)
    idx = torch.zeros(5, 3, dtype=torch.int64, device=device)
    with pytest.raises(ValueError, match="one neighbourhood per row"):
        mops.edge_relu_mean(x, idx[:4])
    with pytest.raises(ValueError, match=r"u must be \(n, C\)"):
        mops.edge_relu_mean(x[0], idx)
    with pytest.raises(TypeError, match="int64"):
        mops.gather_max(x, idx.int())
    with pytest.raises(TypeError, match="dtype"):
        mops.gather_max(x.int(), idx)
    with pytest.raises(ValueError, match=r"offset must be \(m, k, 3\)"):
        mops.gather_offset_linear(x, idx, torch.zeros(5, 3, 2, device=device), torch.zeros(4, 3, device=device))
    with pytest.raises(TypeError, match="share a dtype"):
        mops.gather_offset_linear(x, idx, torch.zeros(5, 3, 3, device=device, dtype=torch.float64),
                                  torch.zeros(4, 3, device=device))
    if device.type == "cpu":  # on CUDA the range is checked by a device-side assert
        with pytest.raises(IndexError, match="valid rows are -1"):
            mops.gather_max(x, idx + 5)
    if torch.cuda.is_available() and device.type == "cuda":
        with pytest.raises(ValueError, match="one device"):
            mops.gather_max(x, idx.cpu())


def test_kernel_side_checks():
    """The C++ launchers check their arguments too, for callers of torch.ops.msecnet.* directly."""
    x = torch.randn(5, 4)
    idx = torch.zeros(5, 3, dtype=torch.int64)
    with pytest.raises(RuntimeError, match=r"idx holds indices in \[-1, 7\]"):
        torch.ops.msecnet.edge_relu_mean(x, torch.cat([idx[:4], torch.tensor([[7, 0, -1]])]))
    with pytest.raises(RuntimeError, match="float16/bfloat16 run on CUDA"):
        torch.ops.msecnet.gather_max(x.half(), idx)
    with pytest.raises(RuntimeError, match=r"weight must have shape \(C, 3\)"):
        torch.ops.msecnet.gather_offset_linear(x, idx, torch.zeros(5, 3, 3), torch.zeros(3, 4))
    with pytest.raises(RuntimeError, match="offset has dtype Double but g has Float"):
        torch.ops.msecnet.gather_offset_linear(x, idx, torch.zeros(5, 3, 3, dtype=torch.float64), torch.zeros(4, 3))
    with pytest.raises(RuntimeError, match="argmax holds indices"):
        torch.ops.msecnet.gather_max_backward(x, torch.full((5, 4), 9, dtype=torch.int64), idx, 5)
    larger = torch.ops.msecnet.edge_relu_mean(x, idx, True)[1]
    with pytest.raises(RuntimeError, match="grad_out must have shape"):
        torch.ops.msecnet.edge_relu_mean_backward(x[:3], x, idx, larger)
    with pytest.raises(RuntimeError, match="larger must be the uint8 counts"):
        torch.ops.msecnet.edge_relu_mean_backward(x, x, idx, larger[:0])
    with pytest.raises(RuntimeError, match="count_larger needs k <= 255"):
        torch.ops.msecnet.edge_relu_mean(x, torch.zeros(5, 256, dtype=torch.int64), True)


def test_offset_linear_backward_kernel_checks():
    """gather_offset_linear_backward's errors name its own arguments (they used to speak of a `g` it
    does not take) and reject a grad_out dtype the kernel lacks (it used to fail in the dispatch with
    "not implemented for 'Long'")."""
    idx = torch.tensor([[0, 1], [5, -1], [2, 2]])
    grad_out, offset, weight = torch.rand(3, 2, 4), torch.rand(3, 2, 3), torch.rand(4, 3)
    op = torch.ops.msecnet.gather_offset_linear_backward
    with pytest.raises(RuntimeError, match="offset has dtype Double but grad_out has Float; cast one"):
        op(grad_out, idx, offset.double(), weight, 6)
    with pytest.raises(RuntimeError, match="weight has dtype Double but grad_out has Float; cast one"):
        op(grad_out, idx, offset, weight.double(), 6)
    with pytest.raises(RuntimeError, match="grad_out has dtype Long; use float32 or float64"):
        op(grad_out.long(), idx, offset.long(), weight.long(), 6)
    with pytest.raises(RuntimeError, match="float16/bfloat16 run on CUDA"):
        op(grad_out.half(), idx, offset.half(), weight.half(), 6)


# ---- neighbour_max: a dense (m, k, C) tensor in, its max over the k slots out ----
NEIGHBOUR_MAX_SHAPES = [(37, 5, 13), (23, 1, 1), (31, 9, 8), (16, 3, 1024), (40, 16, 6), (3, 700, 3)]


@pytest.mark.parametrize("relu", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("shape", NEIGHBOUR_MAX_SHAPES)
def test_neighbour_max_matches_reference(shape, dtype, relu, device, seed):
    x = torch.randn(*shape, dtype=dtype, device=device)
    out = mops.neighbour_max(x, relu)
    assert out.shape == (shape[0], shape[2]) and out.dtype == dtype
    assert torch.equal(out, mops.neighbour_max_reference(x, relu))  # a max is exact
    grad_out = torch.randn_like(out)
    (grad,) = _grads(lambda t: mops.neighbour_max(t, relu), (x,), (0,), grad_out)[1]
    (want,) = _grads(lambda t: mops.neighbour_max_reference(t, relu), (x,), (0,), grad_out)[1]
    torch.testing.assert_close(grad, want, rtol=0, atol=0)  # randn has no ties: one slot each


def test_neighbour_max_gives_a_tie_to_its_first_slot_and_propagates_nan(device):
    x = torch.tensor([[[1.0, -2.0, 0.0], [3.0, -2.0, float("nan")], [3.0, -5.0, 1.0]]], device=device)
    for backend in ("native", "reference"):  # the reference defines the same gradient
        leaf = x.clone().requires_grad_()
        with mops.use_backend(backend):
            out = mops.neighbour_max(leaf, relu=True)
        assert out[0, :2].tolist() == [3.0, 0.0] and out[0, 2].isnan()
        out.backward(torch.ones_like(out))
        # 3.0 ties in slots 1 and 2: slot 1 takes it; relu clipped -2.0, so nothing flows; the NaN's slot
        # takes the NaN's gradient
        assert leaf.grad[0].tolist() == [[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 0.0, 0.0]], backend
    assert mops.neighbour_max(x)[0, 1] == -2.0


@pytest.mark.parametrize("relu", [False, True])
def test_neighbour_max_gradcheck_float64(relu, device, seed):
    # no ties, and no max at relu's kink 0 (where the numerical derivative is 1/2)
    x = (torch.randperm(7 * 4 * 5, dtype=torch.float64, device=device).view(7, 4, 5) - 69.5) / 7
    assert torch.autograd.gradcheck(lambda t: mops.neighbour_max(t, relu), (x.requires_grad_(),))


def test_neighbour_max_empty_and_bad_input(device):
    for shape in [(0, 4, 5), (6, 3, 0)]:
        x = torch.randn(*shape, device=device)
        assert torch.equal(mops.neighbour_max(x), mops.neighbour_max_reference(x))
    with pytest.raises(ValueError, match="k >= 1 slots"):
        mops.neighbour_max(torch.randn(4, 0, 3, device=device))
    with pytest.raises(ValueError, match=r"x must be \(m, k, C\)"):
        mops.neighbour_max(torch.randn(4, 3, device=device))
    with pytest.raises(TypeError, match="dtype"):
        mops.neighbour_max(torch.ones(4, 3, 2, dtype=torch.int64, device=device))
    with pytest.raises(RuntimeError, match="k >= 1 slots per row, got k = 0"):
        torch.ops.msecnet.neighbour_max(torch.randn(4, 0, 3, device=device))
    if device.type == "cpu":
        with pytest.raises(RuntimeError, match="float16/bfloat16 run on CUDA"):
            torch.ops.msecnet.neighbour_max(torch.randn(4, 3, 2).half())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_neighbour_max_cuda_equals_cpu(dtype, seed):
    if not (torch.cuda.is_available() and mops.has_cuda_kernels()):
        pytest.skip("needs CUDA kernels")
    for shape in [(700, 9, 1024), (1001, 16, 64), (33, 7, 5), (5, 1, 9)]:
        x = torch.randn(*shape).to(dtype)
        x[0, 3 % shape[1], 1] = float("nan")
        for relu in (False, True):
            want = mops.neighbour_max(x.float(), relu)  # the CPU kernel on the same (rounded) values
            got = mops.neighbour_max(x.cuda(), relu)
            assert got.dtype == dtype
            torch.testing.assert_close(got.float().cpu(), want, rtol=0, atol=0, equal_nan=True)
        # C - 1 channels (not a whole number of 16-byte packs) and a tensor that starts one element past
        # a 16-byte boundary: both take the one-channel path
        torch.testing.assert_close(mops.neighbour_max(x.cuda()[:, :, 1:]).float().cpu(),
                                   mops.neighbour_max(x.float()[:, :, 1:]), rtol=0, atol=0, equal_nan=True)
        shifted = torch.empty(x.numel() + 1, dtype=dtype, device="cuda")[1:].view(x.shape).copy_(x.cuda())
        assert shifted.is_contiguous() and shifted.data_ptr() % 16 != 0
        torch.testing.assert_close(mops.neighbour_max(shifted).float().cpu(), mops.neighbour_max(x.float()),
                                   rtol=0, atol=0, equal_nan=True)


def test_neighbour_max_opcheck_and_compile(device, seed):
    x = torch.randn(10, 4, 7, device=device)
    for relu in (False, True):
        torch.library.opcheck(torch.ops.msecnet.neighbour_max.default, (x.clone().requires_grad_(), relu))
    compiled = torch.compile(lambda t: mops.neighbour_max(t * 2.0, relu=True).sum(), fullgraph=True,
                             backend="aot_eager")
    leaf = x.clone().requires_grad_()
    loss = compiled(leaf)
    loss.backward()
    want = x.clone().requires_grad_()
    (mops.neighbour_max_reference(want * 2.0, relu=True).sum()).backward()
    torch.testing.assert_close(loss, mops.neighbour_max_reference(x * 2.0, relu=True).sum())
    torch.testing.assert_close(leaf.grad, want.grad)

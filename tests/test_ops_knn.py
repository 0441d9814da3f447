"""msecnet::knn against its pure-PyTorch reference (exact equality, ties to the lowest index), on
the brute-force and grid paths, on the CPU and (where present) CUDA."""
import numpy as np
import pytest
import torch

from msecnet.ops import knn, knn_dense, knn_dense_rows, knn_reference
from msecnet.ops._checks import segment_offsets

CUDA_DTYPES = (torch.float32, torch.float16, torch.bfloat16)


def assert_matches_reference(query, qoff, ref, roff, k):
    idx, dist = knn(query, qoff, ref, roff, k)
    want_idx, want_dist = knn_reference(query, qoff, ref, roff, k)
    assert idx.dtype == torch.int64 and dist.dtype == want_dist.dtype
    mismatch = (idx != want_idx).any(1).nonzero().reshape(-1)
    assert mismatch.numel() == 0, f"rows {mismatch[:5].tolist()} differ: {idx[mismatch[:2]]} vs {want_idx[mismatch[:2]]}"
    assert torch.equal(dist, want_dist)
    return idx, dist


def packed_cloud(sizes, device, dtype=torch.float32, scale=1.0):
    return (torch.rand(sum(sizes), 3) * scale).to(device=device, dtype=dtype), segment_offsets(sizes, device)


# Segment sizes: empty, single point, shorter than most k, odd, the model's 700, and one past the
# brute-force limit of both backends (grid path for small k).
MIXED_SIZES = [0, 1, 5, 37, 700, 0, 2, 5003]


@pytest.mark.parametrize("k", [1, 3, 9, 16, 64, 700, 1024])
def test_self_query_matches_reference(device, seed, k):
    points, off = packed_cloud(MIXED_SIZES, device)
    idx, dist = assert_matches_reference(points, off, points, off, k)
    rows = torch.arange(points.shape[0], device=device)
    assert torch.equal(idx[:, 0], rows), "each point is its own first neighbour"
    assert (dist[:, 0] == 0).all()
    # A segment of 5 points: slots past 5 hold -1 / +inf.
    seg = slice(1, 6)
    if k > 5:
        assert (idx[seg, 5:] == -1).all() and torch.isinf(dist[seg, 5:]).all()


@pytest.mark.parametrize("k", [3, 16, 64, 700])
def test_other_queries_match_reference(device, seed, k):
    ref, roff = packed_cloud(MIXED_SIZES, device)
    qsizes = [3, 0, 7, 1, 350, 4, 0, 999]  # some segments have queries but no refs, or the reverse
    query, qoff = packed_cloud(qsizes, device, scale=1.2)
    query -= 0.1  # some queries fall outside the refs' bounding box
    assert_matches_reference(query, qoff, ref, roff, k)


@pytest.mark.parametrize("k", [1, 9, 16, 100])
def test_duplicates_break_ties_to_lowest_index(device, seed, k):
    # Coordinates on a coarse lattice: many exact duplicates and equal distances.
    points = (torch.rand(6000, 3) * 6).floor().to(device) / 6
    off = segment_offsets([700, 5300], device)
    idx, dist = assert_matches_reference(points, off, points, off, k)
    assert (dist[:, 1:] >= dist[:, :-1]).all()
    same = dist[:, 1:] == dist[:, :-1]
    assert (idx[:, 1:][same] > idx[:, :-1][same]).all()


def degenerate_clouds(n):
    base = torch.rand(n, 3)
    plane = base.clone()
    plane[:, 2] = 0.25
    tilted = base.clone()
    tilted[:, 2] = 0.3 * tilted[:, 0] - 0.2 * tilted[:, 1]
    t = torch.rand(n, 1)
    line = t * torch.tensor([[1.0, 2.0, -0.5]]) + 0.001 * torch.rand(n, 3)
    outlier = base.clone()
    outlier[n // 2] = torch.tensor([1e4, -1e4, 1e4])
    clusters = torch.cat([base[: n // 2] * 0.01, base[n // 2:] * 0.01 + 50.0])
    same = torch.zeros(n, 3) + 0.5
    return {"plane": plane, "tilted_plane": tilted, "line": line, "outlier": outlier, "clusters": clusters,
            "one_point": same}


@pytest.mark.parametrize("case", ["plane", "tilted_plane", "line", "outlier", "clusters", "one_point"])
@pytest.mark.parametrize("k", [16, 100])
def test_degenerate_clouds_on_grid_path(device, seed, case, k):
    n = 4500  # above both backends' brute-force limits
    points = degenerate_clouds(n)[case].to(device)
    off = segment_offsets([n], device)
    queries = points[torch.randperm(n, device=device)[:300]]
    qoff = segment_offsets([300], device)
    assert_matches_reference(queries, qoff, points, off, k)


@pytest.mark.parametrize("k", [3, 16])
def test_far_queries_and_extreme_extents(device, seed, k):
    """A query ~1e9 cell widths off the grid overflowed the int32 cell coordinate (a crash for k <= 9,
    an endless ring walk above); extents whose float geometry overflows or underflows (1e30 in
    float64, 1e-38) crashed or pruned true neighbours: they now get one cell, i.e. brute force."""
    ref, roff = packed_cloud([4500], device)
    far = torch.tensor([[1e9, 0.0, 0.0], [-1e9, 3e8, 0.5], [0.5, 0.5, 0.5]], device=device)
    assert_matches_reference(far, segment_offsets([3], device), ref, roff, k)
    cases = [(torch.float32, 1e-38)] + ([(torch.float64, 1e30), (torch.float64, 1e-38)] if device == "cpu" else [])
    for dtype, scale in cases:
        points, off = packed_cloud([4500], device, dtype=dtype, scale=scale)
        assert_matches_reference(points[:300], segment_offsets([300], device), points, off, k)


def test_large_cloud_grid_path(device, seed):
    n = 60000
    points = torch.rand(n, 3, device=device)
    points[:, 2] *= 0.2  # anisotropic box
    off = segment_offsets([n], device)
    idx, dist = knn(points, off, points, off, 16)
    assert torch.equal(idx[:, 0], torch.arange(n, device=device))
    rows = torch.randperm(n, device=device)[:200]
    want_idx, want_dist = knn_reference(points[rows], segment_offsets([200], device), points, off, 16)
    assert torch.equal(idx[rows], want_idx) and torch.equal(dist[rows], want_dist)
    # Patch extraction: few queries, k = 700.
    centres = points[rows[:50]]
    assert_matches_reference(centres, segment_offsets([50], device), points, off, 700)


def test_fp64_cpu_matches_reference(seed):
    points, off = packed_cloud([700, 4500, 3], "cpu", dtype=torch.float64)
    for k in (16, 64):
        _, dist = assert_matches_reference(points, off, points, off, k)
        assert dist.dtype == torch.float64


def test_empty_inputs(device):
    empty = torch.zeros(0, 3, device=device)
    no_segments = torch.zeros(0, dtype=torch.int32, device=device)
    idx, dist = knn(empty, no_segments, empty, no_segments, 4)
    assert idx.shape == (0, 4) and dist.shape == (0, 4)
    # Queries whose segment has no refs.
    query = torch.rand(5, 3, device=device)
    idx, dist = knn(query, segment_offsets([5], device), empty, segment_offsets([0], device), 3)
    assert (idx == -1).all() and torch.isinf(dist).all()
    idx, _ = knn(empty, segment_offsets([0], device), query, segment_offsets([5], device), 3)
    assert idx.shape == (0, 3)


@pytest.mark.parametrize("k", [3, 16, 40])
def test_dense_api(device, seed, k):
    query = torch.rand(4, 175, 3, device=device)
    ref = torch.rand(4, 350, 3, device=device)
    idx, dist = knn_dense(query, ref, k)
    assert idx.shape == (4, 175, k)
    for b in range(4):
        want_idx, want_dist = knn_reference(query[b], segment_offsets([175], device), ref[b], segment_offsets([350], device), k)
        assert torch.equal(idx[b], want_idx) and torch.equal(dist[b], want_dist)
    short_idx, short_dist = knn_dense(query, ref[:, :10], 16)
    assert (short_idx[..., 10:] == -1).all() and torch.isinf(short_dist[..., 10:]).all()
    assert (short_idx[..., :10] >= 0).all() and (short_idx < 10).all()


# (B, M, N): the model's shapes, a cloud shorter than k, and refs past the brute-force limit (grid).
BATCHED_SHAPES = [(5, 175, 350), (3, 700, 700), (4, 7, 3), (2, 301, 5003)]


@pytest.mark.parametrize("shape", BATCHED_SHAPES)
@pytest.mark.parametrize("k", [1, 3, 9, 16, 64, 700])
def test_batched_equals_packed(device, seed, shape, k):
    """knn_batched (equal segments, planned from the sizes) = knn on the same rows and offsets."""
    batch, m, n = shape
    ref = torch.rand(batch, n, 3, device=device)
    ref[:, n // 2:n // 2 + n // 4] = ref[:, :n // 4]  # duplicates: ties
    query = torch.cat([ref[:, :m // 2], torch.rand(batch, m - m // 2, 3, device=device)], 1)
    idx, dist = knn_dense_rows(query, ref, k)
    want_idx, want_dist = assert_matches_reference(query.reshape(-1, 3), segment_offsets([m] * batch, device),
                                                   ref.reshape(-1, 3), segment_offsets([n] * batch, device), k)
    assert torch.equal(idx, want_idx) and torch.equal(dist, want_dist)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_batched_is_graph_capturable(seed):
    """No device->host sync: the call can be captured and replayed on new points."""
    from msecnet.ops import has_cuda_kernels
    if not has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    for batch, m, n in ((8, 350, 700), (2, 100, 6000)):
        query, ref = torch.rand(batch, m, 3, device="cuda"), torch.rand(batch, n, 3, device="cuda")
        knn_dense_rows(query, ref, 16)  # warm-up outside the capture
        torch.cuda.synchronize()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            idx, dist = knn_dense_rows(query, ref, 16)
        query.copy_(torch.rand_like(query))
        ref.copy_(torch.rand_like(ref))
        graph.replay()
        want_idx, want_dist = knn_dense_rows(query, ref, 16)
        assert torch.equal(idx, want_idx) and torch.equal(dist, want_dist)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("dtype", CUDA_DTYPES)
@pytest.mark.parametrize("k", [3, 16, 64])
def test_cuda_batched_equals_cpu(seed, dtype, k):
    from msecnet.ops import has_cuda_kernels
    if not has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    for batch, m, n in BATCHED_SHAPES:
        ref = torch.rand(batch, n, 3).to(dtype)
        query = torch.rand(batch, m, 3).to(dtype)
        cpu = knn_dense_rows(query.float(), ref.float(), k)
        cuda = knn_dense_rows(query.cuda(), ref.cuda(), k)
        assert torch.equal(cuda[0].cpu(), cpu[0]) and torch.equal(cuda[1].cpu(), cpu[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("dtype", CUDA_DTYPES)
@pytest.mark.parametrize("k", [3, 9, 16, 64, 700])
def test_cuda_equals_cpu(seed, dtype, k):
    from msecnet.ops import has_cuda_kernels
    if not has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    sizes = [700] * 6 + [0, 1, 13, 9000]
    points = torch.rand(sum(sizes), 3).to(dtype)
    points[-9000:-8000] = points[-8000:-7000]  # duplicate points: ties
    off = segment_offsets(sizes, "cpu")
    cpu_idx, cpu_dist = knn(points.float(), off, points.float(), off, k)
    cuda_idx, cuda_dist = knn(points.cuda(), off.cuda(), points.cuda(), off.cuda(), k)
    assert torch.equal(cuda_idx.cpu(), cpu_idx)
    assert torch.equal(cuda_dist.cpu(), cpu_dist)
    # Different queries, with the grid path for large k.
    queries = torch.rand(sum(sizes), 3).to(dtype)
    cpu_idx, _ = knn(queries.float(), off, points.float(), off, k)
    cuda_idx, _ = knn(queries.cuda(), off.cuda(), points.cuda(), off.cuda(), k)
    assert torch.equal(cuda_idx.cpu(), cpu_idx)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_uses_current_stream_and_device(seed):
    from msecnet.ops import has_cuda_kernels
    if not has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    points = torch.rand(20000, 3)
    off = segment_offsets([20000], "cpu")
    want, _ = knn(points, off, points, off, 16)
    stream = torch.cuda.Stream()
    with torch.cuda.stream(stream):
        got, _ = knn(points.cuda(), off.cuda(), points.cuda(), off.cuda(), 16)
    stream.synchronize()
    assert torch.equal(got.cpu(), want)
    if torch.cuda.device_count() > 1:
        got, _ = knn(points.to("cuda:1"), off.to("cuda:1"), points.to("cuda:1"), off.to("cuda:1"), 16)
        assert got.device == torch.device("cuda:1") and torch.equal(got.cpu(), want)


def test_distances_are_differentiable_like_the_reference(device, seed):
    """Gradients of dist2 with respect to query and ref (float64 gradcheck on the CPU; on CUDA, which
    has no float64 kNN, float32 against the reference's autograd), segments shorter than k included."""
    dtype = torch.float64 if device == "cpu" else torch.float32
    sizes, k = [0, 3, 40, 17], 5
    ref, off = packed_cloud(sizes, device, dtype)
    ref[20:23] = ref[4:7]  # duplicates: ties
    query, qoff = packed_cloud([2, 4, 9, 5], device, dtype)
    grad_dist = torch.rand(query.shape[0], k, device=device, dtype=torch.float64 if device == "cpu" else torch.float32)

    def grads(fn):
        q, r = query.clone().requires_grad_(), ref.clone().requires_grad_()
        _, dist = fn(q, qoff, r, off, k)
        torch.autograd.backward(dist, torch.where(torch.isinf(dist), 0, grad_dist))
        return q.grad, r.grad

    for got, want in zip(grads(knn), grads(knn_reference)):
        torch.testing.assert_close(got, want)
    if device == "cpu":
        def finite_dist(q, r):
            return knn(q, qoff, r, off, k)[1].nan_to_num(posinf=0)
        assert torch.autograd.gradcheck(finite_dist, (query.clone().requires_grad_(), ref.clone().requires_grad_()))
    q, r = torch.rand(3, 7, 3, device=device, dtype=dtype), torch.rand(3, 4, 3, device=device, dtype=dtype)
    got_q, got_r = torch.autograd.grad(knn_dense_rows(q.requires_grad_(), r.requires_grad_(), 6)[1]
                                       .nan_to_num(posinf=0).sum(), (q, r))
    want = torch.autograd.grad(knn_reference(q.reshape(-1, 3), segment_offsets([7] * 3, device), r.reshape(-1, 3),
                                             segment_offsets([4] * 3, device), 6)[1].nan_to_num(posinf=0).sum(), (q, r))
    torch.testing.assert_close(got_q, want[0])
    torch.testing.assert_close(got_r, want[1])


def test_distance_gradients_without_any_reference_point(device):
    """A ref with no rows (every segment empty): all slots are missing (-1, +inf), so the gradients
    are zeros, as the reference's; the backward indexed row 0 of the empty ref and raised IndexError."""
    for fn in (knn, knn_reference):
        q = torch.rand(4, 3, device=device).requires_grad_()
        r = torch.zeros(0, 3, device=device).requires_grad_()
        _, dist = fn(q, segment_offsets([1, 3], device), r, segment_offsets([0, 0], device), 2)
        grad_q, grad_r = torch.autograd.grad(dist.nan_to_num(posinf=0).sum(), (q, r))
        assert torch.equal(grad_q, torch.zeros_like(q)) and grad_r.shape == (0, 3)
    q = torch.rand(2, 5, 3, device=device).requires_grad_()
    r = torch.zeros(2, 0, 3, device=device).requires_grad_()
    grad_q, grad_r = torch.autograd.grad(knn_dense_rows(q, r, 3)[1].nan_to_num(posinf=0).sum(), (q, r))
    assert torch.equal(grad_q, torch.zeros_like(q)) and grad_r.shape == (2, 0, 3)


def test_opcheck(device):
    points, off = packed_cloud([30, 0, 17], device)
    query, qoff = packed_cloud([5, 2, 9], device)
    for k in (4, 40):
        torch.library.opcheck(torch.ops.msecnet.knn.default, (query, qoff, points, off, k))
        torch.library.opcheck(torch.ops.msecnet.knn_batched.default,
                              (torch.rand(3, 5, 3, device=device), torch.rand(3, 17, 3, device=device), k))


def test_torch_compile_fullgraph(device):
    @torch.compile(fullgraph=True, backend="aot_eager")
    def neighbour_mean(query, ref):
        idx, _ = knn_dense(query, ref, 8)
        return torch.gather(ref, 1, idx.reshape(idx.shape[0], -1, 1).expand(-1, -1, 3)).view(*idx.shape, 3).mean(2)

    query = torch.rand(2, 20, 3, device=device)
    ref = torch.rand(2, 50, 3, device=device)
    idx, _ = knn_dense(query, ref, 8)
    want = torch.stack([ref[b][idx[b]].mean(1) for b in range(2)])
    torch.testing.assert_close(neighbour_mean(query, ref), want)


def test_python_errors(device):
    points = torch.rand(10, 3, device=device)
    off = segment_offsets([10], device)
    bad = points.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or Inf.*rows: \\[3\\]"):
        knn(bad, off, points, off, 3)
    bad[3, 1] = float("inf")
    with pytest.raises(ValueError, match="NaN or Inf"):
        knn(points, off, bad, off, 3)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        knn(points[:, :2], off, points, off, 3)
    for k in (0, True, 2.0):
        with pytest.raises(ValueError, match="k must be a positive integer"):
            knn(points, off, points, off, k)
    assert torch.equal(knn(points, off, points, off, np.int64(3))[0], knn(points, off, points, off, 3)[0])
    with pytest.raises(TypeError, match="must be int32"):
        knn(points, off.long(), points, off, 3)
    with pytest.raises(ValueError, match="segments"):
        knn(points, segment_offsets([4, 6], device), points, off, 3)
    with pytest.raises(TypeError, match="same dtype"):
        knn(points.double(), off, points, off, 3)
    with pytest.raises(ValueError, match="one device"):
        knn(points, off, points.to("meta"), off.to("meta"), 3)
    with pytest.raises(ValueError, match="must equal the number of rows"):
        knn(points.cpu(), segment_offsets([9], "cpu"), points.cpu(), segment_offsets([10], "cpu"), 3)
    with pytest.raises(ValueError, match="batch"):
        knn_dense(torch.rand(2, 5, 3, device=device), torch.rand(3, 5, 3, device=device), 2)


def test_batched_kernel_errors(device):
    op = torch.ops.msecnet.knn_batched
    with pytest.raises(RuntimeError, match=r"must have shape \(B, N, 3\)"):
        op(torch.rand(5, 3, device=device), torch.rand(2, 5, 3, device=device), 2)
    with pytest.raises(RuntimeError, match="batch"):
        op(torch.rand(2, 5, 3, device=device), torch.rand(3, 5, 3, device=device), 2)
    with pytest.raises(RuntimeError, match="k must be positive"):
        op(torch.rand(2, 5, 3, device=device), torch.rand(2, 5, 3, device=device), 0)
    with pytest.raises(ValueError, match="k must be a positive integer"):
        knn_dense_rows(torch.rand(2, 5, 3, device=device), torch.rand(2, 5, 3, device=device), 0)
    with pytest.raises(TypeError, match="same dtype"):
        knn_dense_rows(torch.rand(2, 5, 3, device=device), torch.rand(2, 5, 3, device=device).double(), 2)
    if device.type == "cpu":  # on CUDA the dense form never syncs, so values go unchecked there
        bad = torch.rand(2, 5, 3)
        bad[1, 2, 0] = float("nan")
        with pytest.raises(ValueError, match=r"NaN or Inf.*rows: \[7\]"):
            knn_dense_rows(bad, torch.rand(2, 5, 3), 2)


def test_kernel_errors(device):
    """The C++ checks, reached when the op is called directly."""
    op = torch.ops.msecnet.knn
    points = torch.rand(10, 3, device=device)
    off = segment_offsets([10], device)
    with pytest.raises(RuntimeError, match="k must be positive"):
        op(points, off, points, off, 0)
    with pytest.raises(RuntimeError, match="1-D int32"):
        op(points, off.long(), points, off, 3)
    with pytest.raises(RuntimeError, match="segments but ref_offsets has"):
        op(points, segment_offsets([4, 6], device), points, off, 3)
    with pytest.raises(RuntimeError, match=r"shape \(n, 3\)"):
        op(points[:, :2].contiguous(), off, points, off, 3)
    with pytest.raises(RuntimeError, match="same dtype"):
        op(points.double(), off, points, off, 3)
    with pytest.raises(RuntimeError, match="must end at the number"):
        op(points, segment_offsets([9], device), points, off, 3)
    with pytest.raises(RuntimeError, match="non-decreasing"):
        op(points, segment_offsets([5, 5], device), points, torch.tensor([7, 3], dtype=torch.int32, device=device), 3)
    if device.type == "cpu":
        with pytest.raises(RuntimeError, match="float32 or float64"):
            op(points.half(), off, points.half(), off, 3)
    else:
        with pytest.raises(RuntimeError, match="float32, float16 or bfloat16"):
            op(points.double(), off, points.double(), off, 3)
        with pytest.raises(RuntimeError, match="is on"):
            op(points, off, points.cpu(), off.cpu(), 3)


@pytest.mark.parametrize("n, k", [(10, 3), (2000, 4), (2000, 16)])  # brute force, grid grouped by cell, grid
def test_kernel_rejects_non_finite_cpu(n, k):
    """Called directly, the CPU kernels used to answer a NaN query with no neighbours at all (-1, +inf)
    and never pick a NaN ref point, silently; now they say which row is bad, as knn() does."""
    points, off = packed_cloud([n], "cpu")
    for value in (float("nan"), float("inf")):
        bad = points.clone()
        bad[7, 0] = value
        with pytest.raises(RuntimeError, match=r"msecnet: query contains NaN or Inf coordinates \(first bad row: 7\)"):
            torch.ops.msecnet.knn(bad, off, points, off, k)
        with pytest.raises(RuntimeError, match=r"msecnet: ref contains NaN or Inf coordinates \(first bad row: 7\)"):
            torch.ops.msecnet.knn(points, off, bad, off, k)
        with pytest.raises(RuntimeError, match=r"msecnet: query contains NaN or Inf.*row: 7\)"):
            torch.ops.msecnet.knn_batched(bad.view(2, -1, 3), points.view(2, -1, 3), k)

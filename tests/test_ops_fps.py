"""Farthest point sampling: the kernels equal the reference (indices, ties to the lowest index) on
CPU and CUDA, CUDA equals CPU in every dtype, bad input gets a clear error."""
import pytest
import torch

from msecnet.ops import fps, fps_dense, fps_reference, has_cuda_kernels
from msecnet.ops._checks import segment_offsets


def _packed(sizes, counts, device, dtype=torch.float32, scale=1.0):
    points = (torch.rand(sum(sizes), 3, dtype=torch.float64) * scale).to(dtype).to(device)
    return points, segment_offsets(sizes, device), segment_offsets(counts, device)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_packed_equals_reference(device, seed, dtype):
    sizes = [1, 7, 700, 333, 2, 129, 64]
    counts = [1, 7, 350, 1, 2, 100, 33]
    points, off, soff = _packed(sizes, counts, device, dtype)
    for start in (0, 1):
        s_counts = [c if s > start else 0 for s, c in zip(sizes, counts)]
        soff = segment_offsets(s_counts, device)
        got = fps(points, off, soff, start=start)
        assert got.dtype == torch.int64 and got.device == points.device
        assert torch.equal(got.cpu(), fps_reference(points.cpu(), off.cpu(), soff.cpu(), start))


def test_dense_equals_reference(device, seed):
    points = torch.randn(5, 301, 3, device=device)
    got = fps_dense(points, 150, start=17)
    assert got.shape == (5, 150)
    for b in range(5):
        n = torch.tensor([301], dtype=torch.int32)
        want = fps_reference(points[b].cpu(), n, torch.tensor([150], dtype=torch.int32), 17)
        assert torch.equal(got[b].cpu(), want)
    assert torch.equal(got[:, 0].cpu(), torch.full((5,), 17))


def test_duplicates_and_ties(device, seed):
    # Points on a coarse grid with many exact copies: distances tie all the time.
    grid = torch.randint(0, 4, (500, 3)).to(torch.float32)
    grid[100:200] = grid[0]
    off, soff = segment_offsets([500], device), segment_offsets([500], device)
    got = fps(grid.to(device), off, soff)
    assert torch.equal(got.cpu(), fps_reference(grid, off.cpu(), soff.cpu()))
    lattice = torch.randint(0, 12, (6000, 3)).to(torch.float32)  # large enough for the CPU bucket tree
    got = fps(lattice.to(device), segment_offsets([6000], device), segment_offsets([700], device), start=2)
    assert torch.equal(got.cpu(), _fps_vectorised(lattice, 700, start=2))
    same = torch.zeros(9, 3, device=device)  # all identical: every distance is 0, lowest index wins
    got = fps(same, segment_offsets([9], device), segment_offsets([4], device), start=5)
    assert got.tolist() == [5, 0, 0, 0]


def test_single_points_and_empty(device):
    points = torch.arange(12, dtype=torch.float32, device=device).view(4, 3)
    got = fps(points, segment_offsets([1, 1, 0, 2], device), segment_offsets([1, 0, 0, 2], device))
    assert got.tolist() == [0, 2, 3]
    empty = fps(points[:0], segment_offsets([], device), segment_offsets([], device))
    assert empty.shape == (0,) and empty.dtype == torch.int64
    assert fps_dense(points.view(1, 4, 3), 0).shape == (1, 0)


def test_large_cloud_bucket_path(device, seed):
    # 20 000 points -> 2 000 samples runs the CPU bucket tree (and the CUDA streaming tail); a
    # clustered cloud (dense blob + sparse shell) and a flat one stress the box bounds.
    n, m = 20000, 2000
    blob = torch.randn(n // 2, 3) * 0.05
    shell = torch.nn.functional.normalize(torch.randn(n // 2 - 1000, 3), dim=1) * 3
    flat = torch.rand(1000, 3) * torch.tensor([5.0, 5.0, 0.0])
    points = torch.cat([blob, shell, flat])[torch.randperm(n)]
    want = _fps_vectorised(points, m, start=3)
    got = fps(points.to(device), segment_offsets([n], device), segment_offsets([m], device), start=3)
    assert torch.equal(got.cpu(), want)


def _fps_vectorised(points, m, start):
    """O(N*M) FPS on one cloud as a torch loop (the reference's arithmetic, faster per round)."""
    x, y, z = points.unbind(1)
    dist = torch.full((points.shape[0],), float("inf"), dtype=points.dtype)
    out, cur = [], start
    for _ in range(m):
        out.append(cur)
        dx, dy, dz = x - x[cur], y - y[cur], z - z[cur]
        torch.minimum(dist, dx * dx + dy * dy + dz * dz, out=dist)
        cur = int(torch.argmax(dist))
    return torch.tensor(out)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64],
                         ids=lambda d: str(d).removeprefix("torch."))
# [70000] and the last case run the cluster kernel on Hopper (segments beyond one block); 150 000
# points overflow a 16-block cluster's registers, so its blocks stream their tails. With
# [70000, 5, 1, 17] the mean size picks the cluster kernel too, so most blocks of the small segments
# hold no rows, and the 17 identical points tie at distance 0 across blocks. The skewed batch puts
# one large segment among many small ones (one block or warp each).
@pytest.mark.parametrize("sizes", [[700] * 9, [3, 5000, 129, 1], [70000], [9000, 20000, 150000],
                                   [70000, 5, 1, 17], [64] * 200 + [20000]],
                         ids=["patches", "mixed", "cluster", "cluster_streamed", "cluster_with_small", "skewed"])
def test_cuda_equals_cpu(seed, dtype, sizes):
    if not (torch.cuda.is_available() and has_cuda_kernels()):
        pytest.skip("needs a GPU and the CUDA kernels")
    counts = [max(1, s // 2) if s < 10000 else 700 for s in sizes]
    points, off, soff = _packed(sizes, counts, "cpu", dtype, scale=50.0)
    if sizes[-1] == 17:
        points[-17:] = points[-17]
    cpu_dtype = torch.float64 if dtype == torch.float64 else torch.float32
    want = fps(points.to(cpu_dtype), off, soff, start=0)  # half values upcast exactly
    got = fps(points.cuda(), off.cuda(), soff.cuda(), start=0, total_samples=sum(counts))
    torch.cuda.synchronize()
    assert torch.equal(got.cpu(), want)


def test_cuda_unmet_requests_get_minus_one_rows(seed):
    """On CUDA nothing validates the offsets' values (that would cost a sync): a large segment that
    asks for more samples than it has gets -1 rows, as do rows past the last segment's samples."""
    if not (torch.cuda.is_available() and has_cuda_kernels()):
        pytest.skip("needs a GPU and the CUDA kernels")
    points, off, _ = _packed([20000, 20000], [1, 1], "cpu")
    soff = segment_offsets([100, 30000], "cpu")
    got = fps(points.cuda(), off.cuda(), soff.cuda(), start=0, total_samples=30100).cpu()
    want = fps(points[:20000], off[:1], soff[:1], start=0)
    assert torch.equal(got[:100], want)
    assert (got[100:] == -1).all()


def test_cuda_runs_on_current_stream_and_device():
    if not (torch.cuda.is_available() and has_cuda_kernels()):
        pytest.skip("needs a GPU and the CUDA kernels")
    device = torch.device("cuda", torch.cuda.device_count() - 1)
    points, off, soff = _packed([700] * 4, [350] * 4, device)
    stream = torch.cuda.Stream(device)
    with torch.cuda.device(device), torch.cuda.stream(stream):
        got = fps(points, off, soff, total_samples=1400)
    stream.synchronize()
    assert torch.equal(got.cpu(), fps_reference(points.cpu(), off.cpu(), soff.cpu()))


def test_opcheck(device, seed):
    points, off, soff = _packed([50, 31], [20, 9], device)
    torch.library.opcheck(torch.ops.msecnet.fps.default, (points, off, soff, 29, 2),
                          test_utils=("test_schema", "test_faketensor", "test_aot_dispatch_dynamic"))


def test_errors(device):
    points, off, soff = _packed([10, 10], [5, 5], device)
    bad = points.clone()
    bad[13, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN or Inf.*13"):
        fps(bad, off, soff)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        fps(points[:, :2], off, soff)
    with pytest.raises(TypeError, match="int32"):
        fps(points, off.long(), soff)
    with pytest.raises(ValueError, match="segment 1 has 10 points but 11"):  # checked where offsets are on the CPU
        fps(points.cpu(), off.cpu(), segment_offsets([5, 11], "cpu"))
    with pytest.raises(ValueError, match="start=10 is outside"):
        fps(points.cpu(), off.cpu(), soff.cpu(), start=10)
    with pytest.raises(ValueError, match="num_samples must be in"):
        fps_dense(points.view(2, 10, 3), 11)
    # True sampled one point, 3.0 was blamed on sample_offsets' dtype, start=1.5 met the op's schema error
    for bad in (True, 3.0):
        with pytest.raises(ValueError, match=f"num_samples must be an integer >= 0, got {bad}"):
            fps_dense(points.view(2, 10, 3), bad)
    with pytest.raises(ValueError, match="start must be an integer >= 0, got 1.5"):
        fps(points, off, soff, start=1.5)
    with pytest.raises(TypeError, match="dtype torch.int64"):
        fps(points.long(), off, soff)
    if device.type == "cuda":
        with pytest.raises(ValueError, match="offsets is on cpu but the points are on cuda"):
            fps(points, off.cpu(), soff)


def test_native_op_checks():
    """The C++ entry point checks on its own too (it is callable without the Python wrapper)."""
    points, off, soff = _packed([10, 10], [5, 5], "cpu")
    op = torch.ops.msecnet.fps
    with pytest.raises(RuntimeError, match="msecnet: segment 0 has 10 points but 12"):
        op(points, off, segment_offsets([12, 0], "cpu"), 12, 0)
    with pytest.raises(RuntimeError, match="msecnet: total_samples = 7 but sample_offsets"):
        op(points, off, soff, 7, 0)
    with pytest.raises(RuntimeError, match="msecnet: points must have shape"):
        op(points.view(-1), off, soff, 10, 0)
    with pytest.raises(RuntimeError, match="msecnet: offsets must be a 1-D int32"):
        op(points, off.long(), soff, 10, 0)
    with pytest.raises(RuntimeError, match="msecnet: fps on the CPU takes float32 or float64"):
        op(points.half(), off, soff, 10, 0)


@pytest.mark.parametrize("size, count", [(10, 6), (5000, 70)])  # the scan and the bucket-tree path
def test_native_op_rejects_non_finite(size, count):
    """Called directly, the CPU kernel must not sample a NaN/Inf point over and over (it used to
    return that row for every later sample): it says which row is bad."""
    points, off, soff = _packed([size], [count], "cpu")
    op = torch.ops.msecnet.fps
    for value in (float("nan"), float("inf")):
        bad = points.clone()
        bad[3, 1] = value
        with pytest.raises(RuntimeError, match=r"msecnet: points contains NaN or Inf coordinates \(first bad row: 3\)"):
            op(bad, off, soff, count, 0)

"""Full-cloud inference: the batched cover equals its sequential definition, the merge equals its
sequential definition, and estimate_normals / `msecnet predict` behave (types, determinism, errors,
files). Small clouds and patches keep it fast on the CPU; the pipeline does not depend on the sizes."""
import copy
import math
import os
import re
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from msecnet import io, ops
from msecnet.cli import main as cli_main
from msecnet.inference import NormalMerger, cover_reference, estimate_normals, patch_cover
from msecnet.inference.cover import neighbourhoods
from msecnet.inference.estimate import distinct_points
from msecnet.model import MSECNet
from msecnet.pretrained import load_weights, save_weights
from msecnet.utils import TooFewPointsError


def _native_knn_works():
    one = torch.tensor([1], dtype=torch.int32)
    try:
        ops.knn(torch.zeros(1, 3), one, torch.zeros(1, 3), one, 1)
        return True
    except (RuntimeError, NotImplementedError):
        return False


@pytest.fixture(scope="module", autouse=True)
def backend():
    """The compiled kernels when this build has them, else the pure-PyTorch references."""
    with ops.use_backend("native" if _native_knn_works() else "reference"):
        yield


def sphere(n):
    """Fibonacci sphere: a smooth closed surface with near-uniform sampling."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    polar = torch.acos(1 - 2 * i / n)
    azimuth = math.pi * (1 + 5 ** 0.5) * i
    return torch.stack([torch.cos(azimuth) * torch.sin(polar), torch.sin(azimuth) * torch.sin(polar),
                        torch.cos(polar)], 1).float()


def with_duplicates(points, seed):
    """A scan-like cloud: some points repeated up to 4 times, and one point repeated 80 times."""
    gen = torch.Generator().manual_seed(seed)
    repeats = torch.randint(1, 5, (points.shape[0],), generator=gen)
    repeats[7] = 80
    return points.repeat_interleave(repeats, dim=0)


def noisy_plane(n, seed):
    gen = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=gen) * 4
    return torch.cat([xy, 0.01 * torch.randn(n, 1, generator=gen)], 1)


CLOUDS = {
    "sphere": lambda seed: sphere(2500),
    "plane_duplicates": lambda seed: with_duplicates(noisy_plane(900, seed), seed),
    "cube_volume": lambda seed: torch.rand(2000, 3, generator=torch.Generator().manual_seed(seed)),
}


@pytest.mark.parametrize("shape", sorted(CLOUDS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_cover_equals_sequential_definition(shape, seed, device):
    points = CLOUDS[shape](seed).to(device)
    patch_size = 48 if shape != "plane_duplicates" else 100  # > the 80 copies of one point
    expected = cover_reference(points, patch_size=patch_size, seed=seed)
    assert torch.equal(patch_cover(points, patch_size=patch_size, seed=seed), expected)
    # the number of candidates per pass changes the work, never the cover
    for first, cap in ((3, 3), (1, 7), (2048, 4096)):
        assert torch.equal(patch_cover(points, patch_size=patch_size, seed=seed, first_candidates=first,
                                       max_candidates=cap), expected)


def test_kept_tie_breaker_draws_equal_fresh_ones(device):
    """initial_potential keeps its last draw and serves smaller clouds of that seed from it: the CPU
    generator's first n of a longer draw must be its draw of n (torch's CPU uniform_ is serial; this
    pins it), and what it returns must be a copy, since the cover adds to it in place."""
    from msecnet.inference import cover
    for seed in (0, 12345, 2 ** 32 - 1):
        cover._kept_draws.clear()
        u = torch.rand(100_003, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        definition = (u * (cover.TIE_BREAK_RANGE * cover.POTENTIAL_ONE)).round().long()
        first = cover.initial_potential(100_003, seed, device)
        assert torch.equal(first.cpu(), definition)
        first += 7  # the caller's tensor is its own
        for n in (1, 15, 16, 17, 999, 65_537, 100_003):
            assert torch.equal(cover.initial_potential(n, seed, device).cpu(), definition[:n]), (seed, n)
        assert torch.equal(cover.initial_potential(200_000, seed, "cpu")[:100_003], definition)  # a longer draw


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_cover_replay_kernel_equals_its_reference(seed, device):
    from msecnet.inference.cover import replay_reference
    gen = torch.Generator().manual_seed(seed)
    for m in (0, 1, 2, 37, 300, 1500):  # 1500: more candidates than the CUDA block has threads
        potential = torch.randint(0, 6, (m,), generator=gen)  # few values: many ties on potential
        rows = torch.randperm(10 * m + 1, generator=gen)[:m]
        table = torch.randint(0, 4, (m, m + 1), generator=gen) * torch.randint(0, 2, (m, m + 1), generator=gen)
        among = table[:, :m]  # a slice of a wider table, as patch_cover passes it
        among.diagonal().fill_(5)  # a centre's own increment (the reference gives it exactly 1)
        for bound in (torch.tensor([-1, -1]), torch.tensor([4, int(rows.max()) // 2 if m else 0])):
            expected, expected_count = replay_reference(potential, rows, bound, among)
            args = [t.to(device) for t in (potential, rows, bound, among)]
            picks, count = ops._lib.ops().cover_replay(*args)
            assert picks.dtype == count.dtype == torch.int64 and picks.device == args[0].device
            assert torch.equal(picks.cpu(), expected) and torch.equal(count.cpu(), expected_count), (m, bound)
    torch.library.opcheck(torch.ops.msecnet.cover_replay.default, tuple(args))
    with pytest.raises(RuntimeError, match="int64"):
        ops._lib.ops().cover_replay(args[0].int(), *args[1:])
    with pytest.raises(RuntimeError, match="among must be"):
        ops._lib.ops().cover_replay(*args[:3], args[3][:-1])
    if args[0].is_cuda:
        with pytest.raises(RuntimeError, match="share one device"):
            ops._lib.ops().cover_replay(*args[:3], args[3].cpu())


def _cover_pass_inputs(seed, device, m, k=60, n=3000):
    """A cover pass's inputs in mid-cover: m candidates of a cloud in which rows 100..179 are copies of
    one point (row 100 is a candidate, so one patch is all duplicates, d²_max = 0), their k-NN, and
    potentials after some earlier picks."""
    from msecnet.inference.cover import initial_potential
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(n, 3, generator=gen)
    points[100:180] = points[100]
    potential = initial_potential(n, seed, "cpu") + (torch.randint(0, 3, (n,), generator=gen) << 32)
    cand = torch.sort(potential, stable=True).indices[:m]
    if not (cand == 100).any():
        cand[0] = 100
    points, potential, cand = points.to(device), potential.to(device), cand.to(device)
    idx, dist2 = neighbourhoods(points, cand, k)
    return points, potential, cand, idx, dist2


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cover_table_kernel_equals_its_reference(seed, device):
    from msecnet.inference.cover import table_reference
    n, k = 3000, 60
    for m in (1, 2, 37, 300):
        _, _, cand, idx, dist2 = _cover_pass_inputs(seed, device, m, k, n)
        for inner, d2 in ((1, dist2), (42, dist2), (k, dist2), (42, dist2.double())):
            increments, among = ops._lib.ops().cover_table(idx, d2, cand, n, inner)
            expected_increments, expected_among = table_reference(idx, d2, cand, n, inner)
            assert increments.dtype == among.dtype == torch.int64 and among.shape == (m, m)
            assert torch.equal(increments, expected_increments) and torch.equal(among, expected_among), (m, inner)
        assert (increments[:, 0] == 1 << 32).all()  # a centre adds exactly 1 to itself
    all_copies = dist2[:, -1] == 0
    assert all_copies.any() and (increments[all_copies] == 1 << 32).all()  # all-duplicate patch: every weight 1
    empty = ops._lib.ops().cover_table(idx[:0], dist2[:0], cand[:0], n, 5)
    assert empty[0].shape == (0, 5) and empty[1].shape == (0, 0)
    torch.library.opcheck(torch.ops.msecnet.cover_table.default, (idx, dist2, cand, n, 42))
    with pytest.raises(RuntimeError, match="inner must lie in"):
        ops._lib.ops().cover_table(idx, dist2, cand, n, k + 1)
    with pytest.raises(RuntimeError, match="dist2 must be"):
        ops._lib.ops().cover_table(idx, dist2[:, :-1], cand, n, 5)
    with pytest.raises(RuntimeError, match="rows must be"):
        ops._lib.ops().cover_table(idx, dist2, cand[:-1], n, 5)
    if idx.is_cpu:  # CUDA checks indices with a device-side assert
        with pytest.raises(RuntimeError, match="idx holds indices"):
            ops._lib.ops().cover_table(idx, dist2, cand, int(idx.max()), 5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cover_commit_kernel_equals_its_reference(seed, device):
    """The commit of real replays and of made-up picks, from covers nearly empty to nearly complete:
    the kept picks, the flag, and the covered marks and potentials it leaves, against tensor ops."""
    from msecnet.inference.cover import commit_reference
    gen = torch.Generator().manual_seed(seed)
    n, k = 3000, 60
    for m in (1, 37, 300):
        _, potential, cand, idx, dist2 = _cover_pass_inputs(seed, device, m, k, n)
        increments, among = ops._lib.ops().cover_table(idx, dist2, cand, n, 42)
        replayed = ops._lib.ops().cover_replay(potential[cand], cand, torch.full((2,), -1, device=device), among)
        count = int(torch.randint(0, m + 1, (1,), generator=gen))
        made_up = torch.full((m,), -1, dtype=torch.int64)
        made_up[:count] = torch.randperm(m, generator=gen)[:count]
        for picks, count in (replayed, (made_up.to(device), torch.tensor([count], device=device))):
            in_patches = torch.zeros(n, dtype=torch.bool, device=device)
            in_patches[idx[picks[:int(count)]].reshape(-1)] = True
            for covered in (torch.zeros(n, dtype=torch.bool, device=device), ~in_patches,  # complete at some pick
                            torch.rand(n, generator=gen).to(device) < 0.9, torch.ones(n, dtype=torch.bool, device=device)):
                got_covered, got_potential = covered.clone(), potential.clone()
                got = ops._lib.ops().cover_commit(picks, count, idx, increments, got_covered, got_potential)
                expected_covered, expected_potential = covered.clone(), potential.clone()
                expected = commit_reference(picks, count, idx, increments, expected_covered, expected_potential)
                assert got.dtype == torch.int64 and got.device == idx.device
                assert torch.equal(got, expected), (m, got, expected)
                assert torch.equal(got_covered, expected_covered) and torch.equal(got_potential, expected_potential)
            assert got.tolist() == [0, 1]  # everything covered before: nothing to keep
    args = (picks, count, idx, increments, covered.clone(), potential.clone())
    torch.library.opcheck(torch.ops.msecnet.cover_commit.default, args)
    with pytest.raises(RuntimeError, match="picks must be"):
        ops._lib.ops().cover_commit(picks[:-1], *args[1:])
    with pytest.raises(RuntimeError, match="covered must be"):
        ops._lib.ops().cover_commit(*args[:4], covered.long(), args[5])
    if idx.is_cpu:
        with pytest.raises(RuntimeError, match="is not a slot"):
            ops._lib.ops().cover_commit(torch.full_like(picks, m), torch.tensor([1]), *args[2:])


def test_cover_reference_backend_equals_the_kernels(device):
    """The pure-PyTorch table and commit drive the same cover as the compiled ops."""
    points = CLOUDS["plane_duplicates"](4).to(device)
    native = patch_cover(points, patch_size=100, seed=4, first_candidates=16, max_candidates=64)
    with ops.use_backend("reference"):
        assert torch.equal(patch_cover(points, patch_size=100, seed=4, first_candidates=16, max_candidates=64), native)


def test_cover_with_more_duplicates_than_a_patch():
    points = torch.cat([torch.zeros(60, 3), torch.rand(300, 3)])  # 60 copies > patch of 40
    centers = patch_cover(points, patch_size=40, seed=3)
    assert torch.equal(centers, cover_reference(points, patch_size=40, seed=3))
    idx, _ = neighbourhoods(points, centers, 40)
    assert torch.equal(idx[:, 0], centers)  # every patch starts at its own centre
    assert torch.bincount(idx.reshape(-1), minlength=points.shape[0]).min() >= 1


def test_cover_covers_every_point_about_two_and_a_half_times_on_a_smooth_surface():
    points = sphere(10000)
    centers = patch_cover(points, patch_size=70, seed=0)
    idx, _ = neighbourhoods(points, centers, 70)
    per_point = torch.bincount(idx.reshape(-1), minlength=points.shape[0])
    assert per_point.min() >= 1
    assert 2.5 <= per_point.float().mean().item() <= 2.85  # MSECNET.md §5: 2.5-2.8 predictions per point
    assert 330 <= centers.numel() <= 420  # ~360-400 patches (same patch/cloud ratio as 700 in 100k)
    assert torch.equal(patch_cover(points, patch_size=70, seed=0), centers)  # deterministic


def _sequential_merge(num_points, idx, normals, decay, gain):
    """The definition: patch by patch, point by point, pred <- decay*pred + gain*s*n."""
    pred = torch.zeros(num_points, 3)
    for p in range(idx.shape[0]):
        for j in range(idx.shape[1]):
            row, n = int(idx[p, j]), normals[p, j]
            s = -1.0 if float(pred[row] @ n) < 0 else 1.0
            pred[row] = decay * pred[row] + gain * s * n
    return torch.nn.functional.normalize(pred, dim=1)


@pytest.mark.parametrize("merge,decay,gain", [("ema", 0.9, 0.1), ("mean", 1.0, 1.0)])
def test_merge_equals_sequential_definition(merge, decay, gain, seed):
    num_points, k = 60, 12
    random_patches = [torch.randperm(num_points)[:k] for _ in range(25)]
    covering = list(torch.randperm(num_points).view(-1, k))  # guarantees every point a prediction
    order = torch.randperm(len(random_patches) + len(covering)).tolist()
    idx = torch.stack([(random_patches + covering)[i] for i in order])
    normals = torch.randn(idx.shape[0], k, 3)
    expected = _sequential_merge(num_points, idx, normals, decay, gain)
    results = []
    for chunk in (1, 10, 4096):  # folded per batch, every other batch, all at the end: the same bits
        merger = NormalMerger(num_points, "cpu", merge, chunk=chunk)
        for start in range(0, idx.shape[0], 7):  # batches fed in patch order equal one long sequence
            merger.update(idx[start:start + 7], normals[start:start + 7])
        results.append(merger.result())
        torch.testing.assert_close(results[-1], expected, rtol=0, atol=1e-6)
    assert all(torch.equal(r, results[0]) for r in results)


@pytest.mark.parametrize("decay,gain", [(0.9, 0.1), (1.0, 1.0)])
def test_merge_fold_kernel_equals_its_reference_bit_for_bit(decay, gain, seed, device):
    from msecnet.inference.merge import fold_reference
    for n, patches, k in ((50, 40, 9), (1, 3, 1), (300, 7, 299), (20, 0, 5)):
        idx = torch.stack([torch.randperm(n)[:k] for _ in range(patches)]) if patches else torch.zeros(0, k).long()
        pred = torch.randn(n, 3) * (torch.rand(n, 1) < 0.5)  # some points start at zero: the first keeps its sign
        args = (pred.to(device), idx.reshape(-1).to(device), torch.randn(idx.numel(), 3, device=device))
        out = ops._lib.ops().merge_fold(*args, decay, gain)
        assert out.device == args[0].device and torch.equal(out, fold_reference(*args, decay, gain)), (n, patches, k)
        assert not torch.equal(out, args[0]) or patches == 0  # a new tensor; pred itself is left alone
        if patches == 40:
            torch.library.opcheck(torch.ops.msecnet.merge_fold.default, (*args, decay, gain))
    pred, rows, vectors = torch.zeros(4, 3, device=device), torch.tensor([0, 3, 3], device=device), torch.ones(3, 3,
                                                                                                           device=device)
    with pytest.raises(RuntimeError, match="pred must be a contiguous"):
        ops._lib.ops().merge_fold(pred.double(), rows, vectors, decay, gain)
    with pytest.raises(RuntimeError, match="a row per entry of rows"):
        ops._lib.ops().merge_fold(pred, rows, vectors[:-1], decay, gain)
    if device.type == "cpu":  # on CUDA the rows are the caller's contract (the cover's own rows)
        with pytest.raises(RuntimeError, match=r"rows holds indices in \[2, 5\] but valid entries are rows 0\.\.3"):
            ops._lib.ops().merge_fold(pred, rows + 2, vectors, decay, gain)
        with pytest.raises(RuntimeError, match=r"rows holds indices in \[-1, 3\] but valid entries are rows 0\.\.3"):
            ops._lib.ops().merge_fold(pred, torch.tensor([-1, 3, 3]), vectors, decay, gain)


def test_merge_refuses_points_without_prediction():
    merger = NormalMerger(5, "cpu")
    merger.update(torch.tensor([[0, 1, 2]]), torch.randn(1, 3, 3))
    with pytest.raises(RuntimeError, match="2 points received no prediction"):
        merger.result()


# ------------------------------------------------------------------------------ estimate_normals
PATCH = 32  # small patches keep the network cheap on the CPU


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return MSECNet(d_fused=256).eval()


@pytest.fixture(scope="module")
def cloud():
    points = sphere(1500).numpy()
    return np.concatenate([points, points[:100]])  # with duplicate points, as real scans have


@pytest.fixture(scope="module")
def numpy_normals(model, cloud):
    return estimate_normals(cloud, model=model, device="cpu", patch_size=PATCH, seed=0)


def test_numpy_in_numpy_out_unit_normals(numpy_normals, cloud):
    assert isinstance(numpy_normals, np.ndarray) and numpy_normals.dtype == np.float32
    assert numpy_normals.shape == cloud.shape
    np.testing.assert_allclose(np.linalg.norm(numpy_normals, axis=1), 1.0, atol=1e-6)
    assert np.isfinite(numpy_normals).all()


def test_torch_in_torch_out_same_seed_same_normals(numpy_normals, model, cloud):
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    points = torch.from_numpy(cloud).double()
    timings = {}
    normals = estimate_normals(points, model=model, patch_size=PATCH, seed=0, precision="tf32", timings=timings)
    assert isinstance(normals, torch.Tensor) and normals.dtype == torch.float64 and normals.device == points.device
    torch.testing.assert_close(normals.norm(dim=1), torch.ones(len(points), dtype=torch.float64), rtol=0, atol=1e-12)
    # same seed (tf32 is fp32 on the CPU) -> the same normals; the global TF32 switches are restored
    np.testing.assert_allclose(normals.numpy(), numpy_normals, rtol=0, atol=1e-6)
    assert (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32) == saved
    assert set(timings) == {"cover", "patches", "forward", "merge"}
    assert model.training is False


def test_a_model_in_training_mode_runs_in_eval_mode_and_gets_its_modes_back(numpy_normals, model, cloud):
    """estimate_normals leaves a model that is wholly in eval mode alone (setting modes walks every
    module); one in training mode, or with one submodule in it, runs in eval mode all the same and
    gets each module's mode back."""
    twin = copy.deepcopy(model)
    twin.train()
    np.testing.assert_array_equal(estimate_normals(cloud, model=twin, device="cpu", patch_size=PATCH, seed=0),
                                  numpy_normals)
    assert all(m.training for m in twin.modules())
    twin.eval()
    pnconv = twin.fusion.alpha  # its forward reads self.training: unfolded layers, batch statistics
    pnconv.train()
    before = [m.training for m in twin.modules()]
    np.testing.assert_array_equal(estimate_normals(cloud, model=twin, device="cpu", patch_size=PATCH, seed=0),
                                  numpy_normals)
    assert [m.training for m in twin.modules()] == before and pnconv.training


def test_pipelined_stages_equal_their_plain_composition(model, cloud):
    """estimate_normals overlaps the cover's passes with the batches; its normals equal those of the
    stages one after the other (cover, patches by a fresh search, forward, merge) bit for bit."""
    from msecnet.inference.estimate import normalised
    from msecnet.patches import extract_patches
    xyz, inverse, _ = distinct_points(normalised(torch.from_numpy(cloud), "cpu"))
    merger = NormalMerger(xyz.shape[0], "cpu")
    with torch.inference_mode():
        patches = extract_patches(xyz, patch_cover(xyz, PATCH, seed=2), k=PATCH)
        for start in range(0, patches.idx.shape[0], 8):
            predicted = model(patches.xyz[start:start + 8])
            merger.update(patches.idx[start:start + 8], predicted @ patches.rotation[start:start + 8].transpose(1, 2))
    expected = torch.nn.functional.normalize(merger.result()[inverse], dim=1).numpy()
    normals = estimate_normals(cloud, model=model, device="cpu", patch_size=PATCH, batch_size=8, seed=2)
    np.testing.assert_array_equal(normals, expected)


def test_progress_bar_ends_full(model, cloud, capsys):
    """The bar's total is an estimate of the cover's batches; it ends at the count it reached."""
    pytest.importorskip("tqdm")
    estimate_normals(cloud, model=model, device="cpu", patch_size=PATCH, batch_size=1, seed=2, progress=True)
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    done, total = re.search(r"(\d+)/(\d+)", last).groups()
    assert done == total and "100%" in last, last


def test_cover_candidate_counts_do_not_change_the_normals(model, cloud):
    run = dict(model=model, device="cpu", patch_size=PATCH, batch_size=8, seed=2)
    default = estimate_normals(cloud, **run)
    for counts in ((1, 3), (5, 13), (4096, 4096)):  # many tiny passes, odd sizes, one pass
        np.testing.assert_array_equal(estimate_normals(cloud, cover_candidates=counts, **run), default)
    for counts in (np.array([5, 13]), torch.tensor([5, 13])):  # their truth value used to be asked
        np.testing.assert_array_equal(estimate_normals(cloud, cover_candidates=counts, **run), default)


def test_same_seed_same_normals_on_each_device(model, cloud, device):
    precision = "bf16" if device.type == "cuda" else "fp32"
    run = dict(model=copy.deepcopy(model), device=device, patch_size=PATCH, precision=precision, seed=4)
    first, second = estimate_normals(cloud, **run), estimate_normals(cloud, **run)
    np.testing.assert_array_equal(first, second)
    np.testing.assert_allclose(np.linalg.norm(first, axis=1), 1.0, atol=1e-6)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cuda_graph_replays_equal_the_eager_forward(model, cloud, precision):
    import warnings

    from msecnet.inference import graphs
    if not ops.has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    graphs.clear_cache()
    run = dict(model=copy.deepcopy(model).cuda(), device="cuda", patch_size=PATCH, precision=precision,
               batch_size=16, seed=3)
    eager = estimate_normals(cloud, cuda_graphs=False, **run)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a failed capture warns and falls back: make it fail here
        recorded = estimate_normals(cloud, **run)  # eager first batch, then capture and replays
        assert [key[2] for key in graphs._cache] == [16]  # the last batch (7 of 119 patches) padded to it
        again = estimate_normals(cloud, **run)  # the last batch's size again: a graph of that size
        last, full = sorted(key[2] for key in graphs._cache)
        assert full == 16 and last % 4 == 0 and last < 16  # padded to a quarter-batch multiple (8 here)
        replayed = estimate_normals(cloud, **run)  # every batch from the cached graphs
    np.testing.assert_array_equal(replayed, estimate_normals(cloud, **run))  # deterministic
    for other in (eager, recorded, again):
        err = np.degrees(np.arccos(np.clip(np.abs((other * replayed).sum(1)), 0, 1)))
        # not bit for bit: cuBLAS may choose other kernels inside a capture and for the padded last
        # batch; the merge's sign alignment magnifies that rounding on this random-weight model
        # (measured on an H100: at most 0.034 degrees in fp32)
        assert np.median(err) < 1e-3 and err.max() < (0.1 if precision == "fp32" else 0.5), (np.median(err), err.max())
    graphs.clear_cache()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_graphs_see_weights_changed_in_place(model, cloud):
    """The graphs read the layers' kept eval-mode weights, so a change in place must give a new capture."""
    from msecnet.inference import graphs
    if not ops.has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    graphs.clear_cache()
    net = copy.deepcopy(model).cuda()
    run = dict(model=net, device="cuda", patch_size=PATCH, batch_size=16, seed=3)
    before = estimate_normals(cloud, cuda_graphs=True, **run)
    with torch.no_grad():  # the head's first layer: kept folded with its BatchNorm
        net.head[0].weight.add_(torch.randn_like(net.head[0].weight))
    recorded = estimate_normals(cloud, cuda_graphs=True, **run)
    eager = estimate_normals(cloud, cuda_graphs=False, **run)
    err = lambda a, b: np.degrees(np.arccos(np.clip(np.abs((a * b).sum(1)), 0, 1)))
    assert np.median(err(recorded, eager)) < 1e-3 and np.median(err(before, eager)) > 0.1
    graphs.clear_cache()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_graphs_of_two_precisions_replay_after_each_other(model, cloud):
    """Each precision keeps its own folded weights, and a graph holds the ones it read: an fp32 graph
    replayed after a bf16 capture (which empties the allocator's cache) must still read live memory."""
    from msecnet.inference import graphs
    if not ops.has_cuda_kernels():
        pytest.skip("this build of msecnet has no CUDA kernels")
    graphs.clear_cache()
    run = dict(model=copy.deepcopy(model).cuda(), device="cuda", patch_size=PATCH, batch_size=16, seed=3,
               cuda_graphs=True)
    err = lambda a, b: np.degrees(np.arccos(np.clip(np.abs((a * b).sum(1)), 0, 1)))
    first = estimate_normals(cloud, precision="fp32", **run)  # records the fp32 graphs
    half = estimate_normals(cloud, precision="bf16", **run)  # records the bf16 graphs
    again = estimate_normals(cloud, precision="fp32", **run)  # replays the fp32 graphs
    # up to the rounding of replays against eager first batches (see the test above)
    assert np.median(err(again, first)) < 1e-3 and err(again, first).max() < 0.1
    assert np.median(err(estimate_normals(cloud, precision="bf16", **run), half)) < 1e-3
    graphs.clear_cache()


def test_cover_candidate_counts_must_be_positive():
    points = torch.rand(200, 3)
    for bad in (dict(first_candidates=0), dict(max_candidates=-3), dict(max_candidates=2.5)):
        with pytest.raises(ValueError, match="must be a positive integer"):
            patch_cover(points, patch_size=20, **bad)


def test_the_graph_key_walks_every_parameter_and_buffer(model):
    """The one-pass walk that keys CUDA graphs (and checks devices) finds what parameters() and
    buffers() find, and the key changes with any of them."""
    from msecnet.inference import graphs
    tensors = graphs.model_tensors(model.modules())
    expected = {id(t) for t in (*model.parameters(), *model.buffers())}
    assert {id(t) for t in tensors} == expected  # a tensor shared by two modules may come twice
    before = graphs.identity(model)
    assert graphs.identity(model, tensors) == before
    buffer = next(b for b in model.buffers() if b.is_floating_point())
    buffer.add_(0)  # in place: a new version
    assert graphs.identity(model) != before


def test_a_short_last_batch_replays_a_smaller_graph(model):
    from msecnet.inference.estimate import _BatchForward
    forward = _BatchForward(model, "fp32", torch.device("cpu"), 128, PATCH, None, False, 4)
    assert [forward.graph_size(n) for n in (1, 16, 32, 33, 100, 127, 128)] == [32, 32, 32, 64, 128, 128, 128]
    assert _BatchForward(model, "fp32", torch.device("cpu"), 3, PATCH, None, False, 4).graph_size(2) == 2
    # a compiled network keeps one size: a new one would compile again
    assert _BatchForward(model, "fp32", torch.device("cpu"), 128, PATCH, None, True, 4).graph_size(16) == 128


def test_a_compiled_network_gets_full_batches_only(model):
    from msecnet.inference.estimate import _BatchForward
    forward = _BatchForward(model, "fp32", torch.device("cpu"), 8, PATCH, None, True, 2)
    sizes = []
    forward.net = lambda xyz: sizes.append(xyz.shape[0]) or xyz[:, 0] * 2  # stands in for the compiled model
    xyz = torch.rand(3, PATCH, 3)
    assert torch.equal(forward(xyz), xyz[:, 0] * 2) and sizes == [8]  # padded, then cut back


def test_graph_sizes_are_recorded_once_and_replayed(model, monkeypatch):
    # The recording logic without a GPU: "graphs" that run the eager forward on the padded batch.
    from msecnet.inference import estimate, graphs
    recorded = {}

    class FakeGraph:
        def __init__(self, forward, size):
            self.forward, self.size, self.replays = forward, size, 0

        def __call__(self, xyz):
            self.replays += 1
            return self.forward(graphs.pad(xyz, self.size))[:xyz.shape[0]]

    monkeypatch.setattr(graphs, "cached", lambda model, size, *config, **identity: recorded.get(size))
    monkeypatch.setattr(graphs, "capture", lambda model, forward, size, *config, **identity:
                        recorded.setdefault(size, FakeGraph(forward, size)))
    graphs.clear_cache()  # no earlier requests
    batches = [torch.randn(n, PATCH, 3) for n in (8, 8, 3)]

    def call(batches, record=True):
        forward = estimate._BatchForward(model, "fp32", torch.device("cpu"), 8, PATCH, None, False, len(batches))
        forward.usable, forward.record = True, record  # as on CUDA with our kernels
        with torch.inference_mode():
            for xyz in batches:
                torch.testing.assert_close(forward(xyz), forward.eager(xyz))

    call(batches)  # the full graph: warm-up, capture, then replays, the last batch padded to it
    assert sorted(recorded) == [8] and recorded[8].replays == 2
    call(batches)  # the last batch's size again: it gets a graph of half a batch
    assert sorted(recorded) == [4, 8] and recorded[8].replays == 4 and recorded[4].replays == 0
    call(batches)
    assert recorded[8].replays == 6 and recorded[4].replays == 1
    call([torch.randn(2, PATCH, 3)], record=False)  # a short run records nothing: the full graph, padded
    assert sorted(recorded) == [4, 8] and recorded[8].replays == 7
    graphs.clear_cache()


def test_padding_a_batch_repeats_its_first_patch():
    from msecnet.inference import graphs
    xyz = torch.randn(3, 5, 3)
    padded = graphs.pad(xyz, 8)
    assert padded.shape == (8, 5, 3) and torch.equal(padded[:3], xyz)
    assert torch.equal(padded[3:], xyz[:1].expand(5, -1, -1)) and graphs.pad(xyz, 3) is xyz


def test_compiled_network_gives_the_eager_normals(model, cloud, device):
    from msecnet.inference import graphs
    run = dict(model=copy.deepcopy(model).to(device), device=device, patch_size=PATCH, batch_size=16, seed=5)
    eager = estimate_normals(cloud, **run)
    compiled = estimate_normals(cloud, compile=True, **run)  # on CUDA: compiled, then replayed as a graph
    err = np.degrees(np.arccos(np.clip(np.abs((eager * compiled).sum(1)), 0, 1)))
    assert np.median(err) < 1e-3 and err.max() < 0.1, (np.median(err), err.max())
    graphs.clear_cache()


def test_merge_mean_and_seed_change_the_result_but_not_the_contract(numpy_normals, model, cloud):
    normals = estimate_normals(cloud, model=model, device="cpu", patch_size=PATCH, seed=1, merge="mean")
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    assert not np.allclose(np.abs(normals), np.abs(numpy_normals), atol=1e-3)


@pytest.mark.parametrize("scale, shift", [(2.0 ** 40, 0.0), (1e20, 0.0), (1e-30, 0.0), (3.7, 5e6), (1.0, -4e5),
                                         (1.5e308, 0.0)])
def test_normals_do_not_depend_on_the_clouds_position_or_scale(numpy_normals, model, cloud, scale, shift):
    """Squared distances of a cloud 1e20 wide overflow float32 and those of one 1e-30 wide underflow:
    every distance ties and the cover needs a patch per point. estimate_normals works on the centred
    cloud scaled by a power of two, so such clouds (and far-from-origin scans) get the same normals:
    bit for bit where the scale is a power of two, to float32 rounding otherwise."""
    exact = math.log2(scale).is_integer() and shift == 0
    moved = cloud * np.float32(scale) if exact else cloud.astype(np.float64) * scale + shift
    normals = estimate_normals(moved, model=model, device="cpu", patch_size=PATCH, seed=0)
    if exact:
        np.testing.assert_array_equal(normals, numpy_normals)
    else:
        np.testing.assert_allclose(np.abs(normals), np.abs(numpy_normals), rtol=0, atol=1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_distinct_points_keep_the_first_copies_in_order(dtype):
    gen = torch.Generator().manual_seed(7)
    xyz = torch.randint(-2, 3, (401, 3), generator=gen).to(dtype) / 2  # signed: the sign bit reaches the key
    xyz[11] = -0.0  # equal to +0.0, so a duplicate of any origin row
    distinct, inverse, first_rows = distinct_points(xyz)
    _, first = np.unique((xyz + 0.0).numpy(), axis=0, return_index=True)
    torch.testing.assert_close(distinct, xyz[np.sort(first)] + 0.0, rtol=0, atol=0)
    torch.testing.assert_close(distinct[inverse], xyz + 0.0, rtol=0, atol=0)
    assert torch.equal(first_rows, torch.from_numpy(np.sort(first)))
    unique = torch.rand(300, 3, generator=gen, dtype=dtype)
    distinct, inverse, first_rows = distinct_points(unique)
    assert torch.equal(distinct, unique) and torch.equal(inverse, torch.arange(300))
    assert torch.equal(first_rows, torch.arange(300))


def test_a_cluster_of_coincident_points_costs_no_extra_patches(numpy_normals, model, cloud):
    """Scanners store missing returns as one position: 400 copies of a point (more than a patch)
    share its normal and leave the rest of the cloud's normals bit for bit as they were."""
    clustered = np.concatenate([cloud, np.repeat(cloud[5:6], 400, axis=0)])
    normals = estimate_normals(clustered, model=model, device="cpu", patch_size=PATCH, seed=0)
    np.testing.assert_array_equal(normals[:len(cloud)], numpy_normals)
    np.testing.assert_array_equal(normals[len(cloud):], np.repeat(numpy_normals[5:6], 400, axis=0))
    with pytest.raises(ValueError, match=f"has {PATCH + 10} points but only 10 distinct positions"):
        estimate_normals(np.repeat(cloud[:10], [PATCH + 1] + [1] * 9, axis=0), model=model, patch_size=PATCH)


def test_bad_input_gets_clear_errors(model, cloud):
    bad = cloud.copy()
    bad[3, 0] = np.nan
    bad[17, 2] = np.inf
    with pytest.raises(ValueError, match=r"NaN or Inf coordinates in 2 rows \(3, 17\)"):
        estimate_normals(bad, model=model, patch_size=PATCH)
    with pytest.raises(TooFewPointsError, match="has 20 points but MSECNet needs at least 32"):
        estimate_normals(cloud[:20], model=model, patch_size=PATCH)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        estimate_normals(cloud[:, :2], model=model, patch_size=PATCH)
    with pytest.raises(ValueError, match="unknown precision"):
        estimate_normals(cloud, model=model, precision="fp8")
    with pytest.raises(ValueError, match="needs a CUDA device"):
        estimate_normals(cloud, model=model, device="cpu", precision="bf16", patch_size=PATCH)
    with pytest.raises(ValueError, match="unknown merge"):
        estimate_normals(cloud, model=model, merge="median")
    with pytest.raises(ValueError, match="cover_candidates must be a pair"):
        estimate_normals(cloud, model=model, patch_size=PATCH, cover_candidates=(64,))
    with pytest.raises(ValueError, match="max_candidates must be a positive integer"):
        estimate_normals(cloud, model=model, patch_size=PATCH, cover_candidates=(64, 0))


# ------------------------------------------------------------------------------ msecnet predict
@pytest.fixture(scope="module")
def weights_file(model, tmp_path_factory):
    path = str(tmp_path_factory.mktemp("weights") / "tiny.pt")
    save_weights(model, path, card={"note": "random test model"})
    return path


@pytest.mark.parametrize("ext", [".xyz", ".ply", ".npy"])
def test_cli_predict_round_trip(ext, weights_file, tmp_path):
    points = sphere(760).numpy()  # a few 700-point patches: the CLI uses the trained patch size
    source, target = str(tmp_path / ("cloud" + ext)), str(tmp_path / ("out" + ext))
    io.write_point_cloud(source, points)
    assert cli_main(["predict", source, "-o", target, "--weights", weights_file, "--device", "cpu"]) == 0
    read_points, normals = io.read_point_cloud(target)
    np.testing.assert_allclose(read_points, points, atol=1e-6)
    expected = estimate_normals(read_points, model=load_weights(weights_file), device="cpu")
    np.testing.assert_allclose(normals, expected, atol=2e-6)


def test_cli_predict_never_overwrites_the_input(weights_file, tmp_path, capsys):
    source = str(tmp_path / "scan.ply")
    io.write_point_cloud(source, sphere(760).numpy())
    before = open(source, "rb").read()
    assert cli_main(["predict", source, "-o", source, "--weights", weights_file, "--device", "cpu"]) == 2
    assert "is an input" in capsys.readouterr().err and open(source, "rb").read() == before
    other = str(tmp_path / "taken.npy")
    np.save(other, np.zeros((3, 3)))
    assert cli_main(["predict", source, "-o", other, "--weights", weights_file]) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize("option, message", [(["--device", "gpu"], "unknown device 'gpu'; use cpu, cuda"),
                                             (["--batch-size", "0"], "expected a positive whole number, got '0'"),
                                             (["--method", "pca", "--k", "-3"], "positive whole number, got '-3'")])
def test_cli_options_are_checked_by_the_parser(option, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli_main(["predict", str(tmp_path / "any.ply"), *option])
    assert message in capsys.readouterr().err


def test_read_only_arrays_are_taken_without_a_warning(model, cloud):
    """np.load(mmap_mode="r") gives read-only arrays; torch.from_numpy warns about those."""
    from msecnet.baselines import estimate_normals_classical
    from msecnet.surface.orient import orient_normals
    frozen = cloud.astype(np.float64)
    frozen.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        normals = estimate_normals(frozen, model=model, device="cpu", patch_size=PATCH, seed=0)
        estimate_normals_classical(frozen, "pca")
        orient_normals(frozen, normals)


def test_far_outliers_leave_a_georeferenced_scan_its_precision(numpy_normals, model, cloud):
    """Missing returns stored at (0, 0, 0) of a UTM scan: a bounding-box centre lies halfway to them,
    where float32's steps are 0.25, and the scan's normals came out 22 degrees off (median). The
    median of the distinct values stays on the scan. (The outliers' own patch and the cover they
    shift still change some rows, as any extra point would.)"""
    from msecnet.inference.estimate import normalised
    moved = np.concatenate([cloud.astype(np.float64) + [512345.0, 4123456.0, 250.0], np.zeros((100, 3))])
    scan = normalised(torch.from_numpy(moved), "cpu")[:len(cloud)].double().numpy()
    scan, expected = scan - scan.mean(0), cloud - cloud.mean(0, dtype=np.float64)
    np.testing.assert_allclose(scan * (np.linalg.norm(expected) / np.linalg.norm(scan)), expected, atol=1e-5)
    normals = estimate_normals(moved, model=model, device="cpu", patch_size=PATCH, seed=0)[:len(cloud)]
    cosine = np.clip(np.abs((normals * numpy_normals).sum(1)), 0, 1)
    assert np.median(np.degrees(np.arccos(cosine))) < 1e-3


def test_the_centre_is_each_axis_lower_median_of_its_distinct_values(device):
    from msecnet.inference.estimate import _distinct_median
    rng = np.random.default_rng(11)
    for n in (1, 2, 7, 1000):
        xyz = rng.integers(-5, 6, (n, 3)).astype(np.float64) * rng.choice([1.0, 0.5], 3)  # many ties
        xyz[rng.random(n) < 0.3] = 0.0
        expected = [np.unique(col)[(len(np.unique(col)) - 1) // 2] for col in xyz.T]
        got = _distinct_median(torch.from_numpy(xyz).to(device))
        np.testing.assert_array_equal(got.cpu().numpy(), expected)


def test_cli_predict_keeps_georeferenced_coordinates(weights_file, tmp_path, capsys):
    shift = np.array([512345.0, 4123456.0, 250.0])  # UTM: float32 would move points by up to 0.25
    points = sphere(760).numpy().astype(np.float64) * 2 + shift
    source, target = str(tmp_path / "utm.xyz"), str(tmp_path / "utm_normals.ply")
    io.write_point_cloud(source, points)
    assert cli_main(["predict", source, "-o", target, "--weights", weights_file, "--device", "cpu"]) == 0
    read_points, normals = io.read_point_cloud(target)
    np.testing.assert_array_equal(read_points, points)
    expected = estimate_normals(points - shift, model=load_weights(weights_file), device="cpu")
    np.testing.assert_allclose(normals, expected, atol=1e-3)
    assert cli_main(["predict", source, "-o", str(tmp_path / "x.ply"), "--weights", source]) == 2
    assert "not a readable msecnet weights file" in capsys.readouterr().err


@pytest.mark.parametrize("preset,expected", [(None, "1"), ("0", "0")])
def test_import_turns_on_huge_pages_for_cpu_tensors_unless_told(preset, expected):
    """`import msecnet` before torch sets THP_MEM_ALLOC_ENABLE (CPU inference page faults) and leaves
    a value the caller chose alone."""
    env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
    if preset is not None:
        env["THP_MEM_ALLOC_ENABLE"] = preset
    out = subprocess.run([sys.executable, "-c", "import msecnet, os; print(os.environ['THP_MEM_ALLOC_ENABLE'])"],
                         env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == expected


def test_the_meta_device_is_refused_before_the_model_moves(model, cloud):
    """'meta' tensors hold no values: refused with a message, and the caller's model is not moved
    there (Module.to works in place, which would have wiped its weights)."""
    with pytest.raises(ValueError, match="device 'meta' holds no values; use cpu or cuda"):
        estimate_normals(cloud, model=model, device="meta", patch_size=PATCH)
    with pytest.raises(ValueError, match="unknown device 'gpu'; use cpu, cuda or cuda:N"):  # torch's list of types
        estimate_normals(cloud, model=model, device="gpu", patch_size=PATCH)
    if not torch.cuda.is_available():  # it said 'cuda' for cuda:1
        with pytest.raises(RuntimeError, match="device 'cuda:1' was asked for but this torch has no usable CUDA"):
            estimate_normals(cloud, model=model, device="cuda:1", patch_size=PATCH)
    assert all(p.device.type == "cpu" for p in model.parameters())
    with pytest.raises(ValueError, match="points are on the 'meta' device, which holds no values"):
        estimate_normals(torch.from_numpy(cloud).to("meta"), model=model, device="cpu", patch_size=PATCH)


def test_odd_keyword_values_get_clear_errors(numpy_normals, model, cloud):
    run = dict(model=model, device="cpu", patch_size=PATCH)
    with pytest.raises(ValueError, match="seed must be an integer .*, got None"):
        estimate_normals(cloud, **{**run, "seed": None})
    with pytest.raises(ValueError, match="seed must be an integer .*, got 1.5"):
        estimate_normals(cloud, **{**run, "seed": 1.5})
    with pytest.raises(ValueError, match=r"seed must be an integer .*, got 1180591620717411303424"):
        estimate_normals(cloud, **{**run, "seed": 2 ** 70})
    with pytest.raises(TypeError, match="timings must be a dict that receives seconds per stage, got list"):
        estimate_normals(cloud, **{**run, "timings": []})
    for seed in (2 ** 32, -1):  # accepted before, they repeated the covers of seeds 0 and 2**32 - 1
        with pytest.raises(ValueError, match=rf"seed must be an integer in \[0, 2\*\*32\) .*, got {seed}"):
            estimate_normals(cloud, **{**run, "seed": seed})
    with pytest.raises(ValueError, match="patch_size must be a positive integer, got 0"):
        estimate_normals(cloud, **{**run, "patch_size": 0})
    with pytest.raises(ValueError, match="batch_size must be a positive integer, got True"):
        estimate_normals(cloud, **run, batch_size=True)
    with pytest.raises(ValueError, match=r"cover_candidates must be a pair \(first, max\) .*, got 5"):
        estimate_normals(cloud, **run, cover_candidates=5)
    with pytest.raises(ValueError, match="viewpoint orients the normals; pass oriented=True as well"):
        estimate_normals(cloud, **run, viewpoint=(0.0, 0.0, 5.0))  # would come back unoriented, silently
    with pytest.raises(TypeError, match=r"model must be an MSECNet .*load_pretrained\(name\).*, got str"):
        estimate_normals(cloud, **{**run, "model": "msecnet-d512-suite"})
    with pytest.raises(TypeError, match=r"model must be an MSECNet .*, got Linear"):  # it ran and gave garbage
        estimate_normals(cloud, **{**run, "model": torch.nn.Linear(3, 3)})
    # numpy integers are integers (as for ops.knn's k)
    normals = estimate_normals(cloud, **{**run, "patch_size": np.int64(PATCH)}, batch_size=np.int64(16),
                               seed=np.int64(0))
    np.testing.assert_array_equal(normals, numpy_normals)

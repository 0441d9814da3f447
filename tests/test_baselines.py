"""PCA and jet normals through msecnet.ops.knn: exactness on simple surfaces, an independent numpy +
scipy implementation, invariances, errors, CPU/CUDA agreement and Open3D on the official armadillo."""
import os

import numpy as np
import pytest
import torch

from msecnet import io
from msecnet.baselines import estimate_normals_classical
from msecnet.utils import TooFewPointsError


pytestmark = pytest.mark.usefixtures("built_backend")


def _angles(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    cos = np.abs((a * b).sum(1)) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    return np.degrees(np.arccos(np.clip(cos, 0, 1)))


def _paraboloid(n=2500, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-1, 1, size=(n, 2))
    z = 0.5 * xy[:, 0] ** 2 - 0.3 * xy[:, 1] ** 2 + 0.2 * xy[:, 0] * xy[:, 1]
    p = np.c_[xy, z]
    grad = np.c_[-(xy[:, 0] + 0.2 * xy[:, 1]), -(-0.6 * xy[:, 1] + 0.2 * xy[:, 0]), np.ones(n)]
    return p, grad / np.linalg.norm(grad, axis=1, keepdims=True)


@pytest.mark.parametrize("method", ["pca", "jet"])
def test_plane_is_exact(method):
    rng = np.random.default_rng(1)
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    p = rng.uniform(-1, 1, size=(1500, 2)) @ basis[:, :2].T + 3.0
    est = estimate_normals_classical(p, method, 16).numpy()
    assert _angles(est, np.tile(basis[:, 2], (1500, 1))).max() < 1e-5


def test_jet_fits_a_quadric_and_beats_pca():
    p, n = _paraboloid()
    inner = np.nonzero(np.abs(p[:, :2]).max(1) < 0.8)[0]  # away from the border
    jet = estimate_normals_classical(p, "jet", 20, query_idx=inner).numpy()
    pca = estimate_normals_classical(p, "pca", 20, query_idx=inner).numpy()
    # the fit is in the neighbourhood's PCA frame (as in CGAL), where the quadric is only nearly a
    # quadric graph: hundredths of a degree remain, against PCA's curvature bias of ~0.65 degrees
    assert _angles(jet, n[inner]).mean() < 0.05 and _angles(jet, n[inner]).max() < 0.2
    assert _angles(pca, n[inner]).mean() > 10 * _angles(jet, n[inner]).mean()


def test_pca_matches_an_independent_implementation():
    """numpy eigh on neighbourhoods found by scipy's cKDTree (an independent kNN)."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(5)
    p = rng.normal(size=(1200, 3)) * [1.0, 0.7, 0.2]
    _, idx = cKDTree(p).query(p, k=12)
    nb = p[idx] - p[idx].mean(1, keepdims=True)
    want = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))[1][:, :, 0]
    got = estimate_normals_classical(p, "pca", 12).numpy()
    assert np.percentile(_angles(got, want), 99) < 1e-6


@pytest.mark.parametrize("method", ["pca", "jet"])
def test_rigid_motion_and_subset_equivariance(method):
    p, _ = _paraboloid(1500, seed=2)
    rng = np.random.default_rng(3)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    full = estimate_normals_classical(p, method, 16).numpy()
    moved = estimate_normals_classical(p @ rot.T + [5.0, -2.0, 1.0], method, 16).numpy()
    assert np.percentile(_angles(moved, full @ rot.T), 99) < 1e-4
    sub = np.array([7, 0, 1499, 300])
    np.testing.assert_allclose(estimate_normals_classical(p, method, 16, query_idx=sub).numpy(), full[sub])
    assert torch.is_tensor(estimate_normals_classical(torch.from_numpy(p).float(), method, 16))


def test_bad_input_errors():
    p = np.random.default_rng(0).normal(size=(10, 3))
    with pytest.raises(ValueError, match="only 10 points|has 10 points"):
        estimate_normals_classical(p, "pca", 16)
    with pytest.raises(ValueError, match="has 0 points"):
        estimate_normals_classical(p[:0], "pca", 16)
    with pytest.raises(ValueError, match="jet needs an integer k >= 6"):
        estimate_normals_classical(p, "jet", 4)
    with pytest.raises(ValueError, match="unknown classical method"):
        estimate_normals_classical(p, "mls", 8)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        estimate_normals_classical(p[:, :2], "pca", 3)
    with pytest.raises(TypeError, match="points must hold real coordinates, got dtype torch.bool"):
        estimate_normals_classical(p > 0, "pca", 4)  # as estimate_normals: not a lattice of 0s and 1s
    with pytest.raises(ValueError, match="query_idx must be integer row indices, got bool"):
        estimate_normals_classical(p, "pca", 4, query_idx=np.ones(10, bool))  # a mask would read as rows 0 and 1
    with pytest.raises(ValueError, match="query_idx must be integer row indices, got float"):
        estimate_normals_classical(p, "pca", 4, query_idx=[1.5])
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"points contains NaN or Inf coordinates \(first bad rows: \[3\]\)"):
        estimate_normals_classical(bad, "pca", 4)
    # nested lists are taken as estimate_normals takes them (they used to be refused); text is not
    torch.testing.assert_close(estimate_normals_classical(p.tolist(), "pca", 4), estimate_normals_classical(p, "pca", 4))
    with pytest.raises(TypeError, match="points must be a numeric \\(n, 3\\) array or tensor, got list of dtype <U1"):
        estimate_normals_classical([["a", "b", "c"]] * 10, "pca", 4)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_copies_of_points_get_the_normals_of_the_cloud_without_them(dtype):
    """A cloud stored 8 times over put 8 copies of 2 positions among a point's 16 neighbours: PCA and
    jet gave 45 degrees on average on a paraboloid (jet in float32 raised a singular-matrix error)."""
    p, truth = _paraboloid(1500, seed=2)
    stored = np.repeat(p, 8, axis=0)
    for method in ("pca", "jet"):
        once = estimate_normals_classical(p, method, 16, dtype=dtype).numpy()
        copies = estimate_normals_classical(stored, method, 16, dtype=dtype).numpy()
        np.testing.assert_array_equal(copies, np.repeat(once, 8, axis=0))
        assert np.median(_angles(copies, np.repeat(truth, 8, axis=0))) < 2
        subset = estimate_normals_classical(stored, method, 16, query_idx=[5, 8 * 700 + 3], dtype=dtype).numpy()
        np.testing.assert_array_equal(subset, once[[0, 700]])
    with pytest.raises(TooFewPointsError, match="has 80 points but only 10 distinct positions, fewer than k = 16"):
        estimate_normals_classical(np.repeat(p[:10], 8, axis=0), "pca", 16)


def test_an_empty_query_gives_no_normals():
    p, _ = _paraboloid(500, seed=1)
    for query in ([], np.zeros(0, np.int64)):  # the filter kept no point
        assert estimate_normals_classical(p, "pca", 8, query_idx=query).shape == (0, 3)


def test_numpy_integers_are_integers():
    p, _ = _paraboloid(500, seed=1)
    np.testing.assert_array_equal(estimate_normals_classical(p, "jet", np.int64(12), query_idx=np.int32([4, 2])),
                                  estimate_normals_classical(p, "jet", 12, query_idx=[4, 2]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("method", ["pca", "jet"])
def test_cuda_agrees_with_cpu(method):
    p, _ = _paraboloid(3000, seed=4)
    cpu = estimate_normals_classical(p, method, 24).numpy()
    gpu = estimate_normals_classical(p, method, 24, device="cuda").cpu().numpy()
    assert np.percentile(_angles(cpu, gpu), 99.9) < 1e-3


def test_pca_matches_open3d_on_official_armadillo(shared_dir, built_backend):
    """PCA, k = 16, on the .pidx points of the official armadillo100k agrees with Open3D's
    estimate_normals(KDTreeSearchParamKNN(16)) to 0.01 degrees (all 5000 points with the compiled
    kernels; the first 200 on the slow pure-PyTorch reference)."""
    o3d = pytest.importorskip("open3d")
    shape = io.read_pcpnet_shape(os.path.join(shared_dir, "data", "pcpnet"), "armadillo100k")
    query = shape.pidx if built_backend == "native" else shape.pidx[:200]
    ours = estimate_normals_classical(shape.points, "pca", 16, query_idx=query).numpy()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(shape.points.astype(np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=16))
    theirs = np.asarray(cloud.normals)[query]
    assert _angles(ours, theirs).max() < 0.01
    rmse = lambda n: np.sqrt(np.mean(_angles(n, shape.normals[query]) ** 2))  # noqa: E731
    assert abs(rmse(ours) - rmse(theirs)) < 0.01


@pytest.mark.parametrize("method", ["pca", "jet"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_georeferenced_float64_cloud_gives_the_normals_of_the_unshifted_one(method, dtype):
    """A radius-2 sphere at UTM-like coordinates in float64, called directly (not through
    predict_normals): centred in float64 inside, so fits in float32 do not see the offset either."""
    rng = np.random.default_rng(6)
    p = rng.normal(size=(3000, 3))
    p *= 2 / np.linalg.norm(p, axis=1, keepdims=True)
    near = estimate_normals_classical(p, method, 16, dtype=dtype).numpy()
    far = estimate_normals_classical(p + [512345.0, 4123456.0, 250.0], method, 16, dtype=dtype).numpy()
    assert np.linalg.norm(np.cross(far, near), axis=1).max() < 1e-6  # sines: exact at tiny angles
    assert _angles(far, p).max() < 5  # radial, the sphere's normals


@pytest.mark.parametrize("method", ["pca", "jet"])
@pytest.mark.parametrize("scale", [1e20, 1e-30])
def test_float32_clouds_of_any_unit_give_the_same_normals(method, scale):
    """Squared distances of a float32 cloud 1e20 wide overflow and those of one 1e-30 wide underflow,
    so every neighbour would tie; scaled by a power of two inside, they give the normals of the cloud
    at unit size (README: any finite coordinates work)."""
    rng = np.random.default_rng(6)
    p = rng.normal(size=(3000, 3))
    p *= 2 / np.linalg.norm(p, axis=1, keepdims=True)
    unit = estimate_normals_classical(p.astype(np.float32), method, 16).numpy()
    scaled = estimate_normals_classical((p * scale).astype(np.float32), method, 16).numpy()
    assert np.linalg.norm(np.cross(scaled, unit), axis=1).max() < 1e-4

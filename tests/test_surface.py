"""Normal orientation, Poisson reconstruction and rendering (msecnet.surface)."""
import os
import sys
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull, cKDTree

from msecnet import cli
from msecnet.io import CloudFormatError, read_normals, read_pcpnet_shape, read_point_cloud, write_point_cloud
from msecnet.ops import use_backend
from msecnet.surface import orient_normals, poisson_reconstruct, read_mesh, write_mesh
from msecnet.surface.render import cluster_vertices


@pytest.fixture(autouse=True)
def reference_knn():
    """Small clouds run kNN on the pure-PyTorch reference: these tests check orientation, and the
    kernels are checked against the reference elsewhere."""
    with use_backend("reference"):
        yield


def sphere(n, rng, centre=(0.0, 0.0, 0.0), radius=1.0):
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return np.asarray(centre) + radius * normals, normals


def torus(n, rng, big=1.0, small=0.35):
    # Area-uniform samples: the surface element grows with the distance from the axis.
    u = rng.uniform(0, 2 * np.pi, 4 * n)
    v = rng.uniform(0, 2 * np.pi, 4 * n)
    keep = rng.uniform(0, big + small, 4 * n) < big + small * np.cos(v)
    u, v = u[keep][:n], v[keep][:n]
    normals = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
    centre = np.stack([big * np.cos(u), big * np.sin(u), np.zeros_like(u)], 1)
    return centre + small * normals, normals


def random_flips(normals, rng):
    return normals * rng.choice([-1.0, 1.0], size=len(normals))[:, None]


def test_sphere_exact(seed):
    rng = np.random.default_rng(seed)
    points, outward = sphere(3000, rng)
    oriented = orient_normals(points, random_flips(outward, rng))
    np.testing.assert_allclose(oriented, outward)


def test_torus_exact(seed):
    rng = np.random.default_rng(seed)
    points, outward = torus(4000, rng)
    oriented = orient_normals(points, random_flips(outward, rng), k=8)
    np.testing.assert_allclose(oriented, outward)


def test_each_component_gets_its_own_seed(seed):
    rng = np.random.default_rng(seed)
    a, na = sphere(1500, rng, centre=(0, 0, 0))
    b, nb = sphere(1200, rng, centre=(5, 1, -2), radius=0.7)
    points, outward = np.concatenate([a, b]), np.concatenate([na, nb])
    oriented = orient_normals(points, random_flips(outward, rng))
    np.testing.assert_allclose(oriented, outward)


def test_a_graph_in_fragments_is_named(seed):
    """k = 1 or 2 cuts a sphere into hundreds of fragments, each oriented on its own: a warning says
    so; two objects and a few stray points at k = 10 are not fragments."""
    rng = np.random.default_rng(seed)
    points, outward = sphere(3000, rng)
    for k in (1, 2):
        with pytest.warns(UserWarning, match=r"splits into \d+ fragments of fewer than 100 points, holding "
                                             r"\d+% of the points.*raise k"):
            orient_normals(points, random_flips(outward, rng), k=k)
    b, nb = sphere(1200, rng, centre=(5, 1, -2), radius=0.7)
    strays = rng.uniform(10, 20, size=(5, 3))
    points = np.concatenate([points, b, strays])
    normals = np.concatenate([outward, nb, np.tile([[0.0, 0.0, 1.0]], (5, 1))])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        orient_normals(points, random_flips(normals, rng))


def test_repeated_points_orient_with_their_surface(seed):
    """A point stored more than k times (merged scans, or a cloud upsampled by repetition) had only
    its own copies as neighbours: every such group became a component seeded on its own, and about
    half the groups of a sphere pointed inward. The graph is built over the distinct positions."""
    rng = np.random.default_rng(seed)
    points, outward = sphere(600, rng)
    points, outward = np.repeat(points, 12, axis=0), np.repeat(outward, 12, axis=0)
    oriented = orient_normals(points, random_flips(outward, rng))
    np.testing.assert_allclose(oriented, outward)
    single = orient_normals(np.zeros((5, 3)), random_flips(np.repeat(outward[:1], 5, axis=0), rng))
    np.testing.assert_allclose(single, np.repeat(single[:1], 5, axis=0))  # one position, one sign


def test_viewpoint_orients_a_scan_towards_the_scanner(seed):
    rng = np.random.default_rng(seed)
    points, outward = sphere(4000, rng)
    seen = points[:, 2] > 0.25  # what a scanner at (0, 0, 5) sees of the unit sphere
    points, outward = points[seen], outward[seen]
    oriented = orient_normals(points, random_flips(outward, rng), viewpoint=(0.0, 0.0, 5.0))
    np.testing.assert_allclose(oriented, outward)
    inward = orient_normals(points, outward, viewpoint=torch.tensor([0.0, 0.0, 0.0]))
    np.testing.assert_allclose(inward, -outward)


def test_torch_in_torch_out_and_lengths_kept(seed):
    rng = np.random.default_rng(seed)
    points, outward = sphere(800, rng)
    scaled = random_flips(outward, rng) * rng.uniform(0.5, 2.0, size=(len(points), 1))
    result = orient_normals(torch.from_numpy(points).float(), torch.from_numpy(scaled).float())
    assert isinstance(result, torch.Tensor) and result.dtype == torch.float32
    expected = np.abs(scaled) * np.sign(outward)
    np.testing.assert_allclose(result.numpy(), expected, rtol=1e-6, atol=1e-6)




@pytest.fixture(scope="module")
def flat_ellipsoid():
    """(points, randomly flipped normals, their orientation) of an ellipsoid 0.24 thick and 4 wide,
    whose thin rim the graph's edge weights must see."""
    rng = np.random.default_rng(3)
    axes = np.array([2.0, 2.0, 0.12])
    outward, _ = sphere(3000, rng)
    points = outward * axes
    outward = outward / axes
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    flipped = random_flips(outward, rng)
    with use_backend("reference"):
        oriented = orient_normals(points, flipped)
    np.testing.assert_allclose(oriented, outward)
    return points, flipped, oriented


@pytest.mark.parametrize("scale, shift, dtype", [(1.0, (512345.0, 4123456.0, 250.0), np.float64),
                                                 (1e20, (0.0, 0.0, 0.0), np.float32),
                                                 (1e-30, (0.0, 0.0, 0.0), np.float32)])
def test_orientation_does_not_depend_on_the_clouds_position_or_scale(flat_ellipsoid, scale, shift, dtype):
    """float32 edges of a georeferenced scan (UTM) are rounded to 0.5, and the squared lengths of
    clouds 1e20 or 1e-30 wide overflow or underflow; centred and scaled by a power of two first,
    such clouds orient as the one at the origin."""
    points, flipped, near = flat_ellipsoid
    moved = torch.from_numpy((points * scale + shift).astype(dtype))
    far = orient_normals(moved, torch.from_numpy(flipped)).numpy()
    assert np.mean(np.einsum("ij,ij->i", far, near) > 0) > 0.999

@pytest.mark.parametrize("name", ["armadillo100k", "bunny100k"])
def test_official_normals_with_random_flips(shared_dir, name, seed):
    shape = read_pcpnet_shape(os.path.join(shared_dir, "data", "pcpnet"), name, use_cache=False, fields=("normals",))
    points, truth = shape.points.astype(np.float64), shape.normals.astype(np.float64)
    # scipy's tree stands in for kNN on 100k points, so the test does not depend on the compiled
    # kernels; the benchmark runs the same cloud through msecnet.ops.knn.
    neighbors = cKDTree(points).query(points, 11)[1]
    oriented = orient_normals(points, random_flips(truth, np.random.default_rng(seed)), neighbors=neighbors)
    agreement = float(np.mean(np.einsum("ij,ij->i", oriented, truth) > 0))
    assert agreement >= 0.99, f"{name}: only {agreement:.2%} of the signs agree with the official normals"


@pytest.mark.parametrize("noise", [0.0, 0.05, 0.1])
def test_a_cube_orients_outward_on_every_face(seed, noise):
    """Across a cube's edges the faces' normals are perpendicular, so their dot product (exactly 0 for
    exact normals) left each face's sign to chance: 50-83 % outward. The convexity test decides there."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, 6, 20000)
    axis, side = face // 2, np.where(face % 2, 1.0, -1.0)
    points = rng.uniform(-1, 1, (20000, 3))
    points[np.arange(20000), axis] = side
    outward = np.zeros((20000, 3))
    outward[np.arange(20000), axis] = side
    noisy = outward + rng.normal(scale=noise, size=outward.shape)
    rotation = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    points = points @ rotation.T
    neighbors = cKDTree(points).query(points, 11)[1]  # 20 000 points: the reference kNN would take 30 s
    oriented = orient_normals(points, random_flips(noisy, rng) @ rotation.T, neighbors=neighbors)
    # a face is a sixth of the points: one flipped face would leave ~83 %; noise may flip a point or two
    assert np.mean(np.einsum("ij,ij->i", oriented, outward @ rotation.T) > 0) >= 0.999


@pytest.mark.parametrize("case", ["plane, positions noisy", "sphere, positions noisy", "sphere stored twice"])
def test_noisy_positions_and_near_copies_stay_consistent(seed, case):
    """Between nearly parallel normals, an edge leaves the tangent planes through position noise or a
    near-copy of a point: the convexity test must not decide there (it flipped 12-47 % of a noisy plane
    and half a noisy sphere)."""
    rng = np.random.default_rng(seed)
    if case.startswith("plane"):
        points = np.c_[rng.uniform(-1, 1, (20000, 2)), rng.normal(scale=0.005, size=20000)]
        truth = np.tile([0.0, 0.0, 1.0], (20000, 1))
    else:
        points, truth = sphere(20000 if "noisy" in case else 10000, rng)
        if "noisy" in case:
            points = points + rng.normal(scale=0.005, size=points.shape)
        else:
            points, truth = np.r_[points, points + 1e-6], np.r_[truth, truth]
    neighbors = cKDTree(points).query(points, 11)[1]
    oriented = orient_normals(points, random_flips(truth, rng), neighbors=neighbors)
    agree = np.mean(np.einsum("ij,ij->i", oriented, truth) > 0)
    assert max(agree, 1 - agree) >= 0.999 if case.startswith("plane") else agree >= 0.999


def test_bad_input_is_named():
    points = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(ValueError, match="same shape"):
        orient_normals(points, points[:40])
    bad = points.copy()
    bad[7, 1] = np.nan
    with pytest.raises(ValueError, match=r"normals contains NaN or Inf \(first bad rows: \[7\]\)"):
        orient_normals(points, bad)
    zero = points.copy()
    zero[3] = 0
    with pytest.raises(ValueError, match="zero-length"):
        orient_normals(points, zero)
    with pytest.raises(ValueError, match="k must be a positive integer"):
        orient_normals(points, points, k=0)
    with pytest.raises(ValueError, match="viewpoint must be 3 finite"):
        orient_normals(points, points, viewpoint=(0, 1))
    with pytest.raises(ValueError, match="shape \\(n, 3\\)"):
        orient_normals(points[:, :2], points[:, :2])


@pytest.mark.parametrize("case", ["one point", "copies of one point", "depth 1", "bool depth", "zero normal"])
def test_poisson_refuses_what_crashes_open3d(case, monkeypatch):
    """Open3D segfaults on fewer than 3 distinct points and aborts the process at depth 1: refused before
    it is imported (so without Open3D too), as is a zero normal, which Open3D takes as 'bad data'."""
    monkeypatch.setitem(sys.modules, "open3d", None)  # a check that reached Open3D would raise RuntimeError
    points, normals = sphere(100, np.random.default_rng(0))
    depth = {"depth 1": 1, "bool depth": True}.get(case, 8)
    if case == "one point":
        points, normals = points[:1], normals[:1]
    elif case == "copies of one point":
        points, normals = np.repeat(points[:1], 5, axis=0), normals[:5]
    elif case == "zero normal":
        normals[4] = 0
    message = {"depth 1": "depth", "bool depth": "depth", "zero normal": "zero-length"}.get(case, "3 distinct points")
    with pytest.raises(ValueError, match=message):
        poisson_reconstruct(points, normals, depth=depth)


def test_missing_open3d_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    points, normals = sphere(100, np.random.default_rng(0))
    with pytest.raises(RuntimeError, match=r"pip install msecnet\[recon\]"):
        poisson_reconstruct(points, normals)


def test_poisson_keeps_georeferenced_clouds_precise(monkeypatch):
    """Open3D's Poisson runs in float32 from its first step: it casts each coordinate on reading
    (Execute<float>, SurfaceReconstructionPoisson.cpp), which rounds a UTM northing to 0.5 m and
    the mesh with it. A stand-in for Open3D that does the same returns the cloud as its vertices."""
    def poisson(cloud, depth, scale, linear_fit):
        vertices = np.asarray(cloud.points, dtype=np.float32).astype(np.float64)
        return SimpleNamespace(vertices=vertices, triangles=np.array([[0, 1, 2]])), np.ones(len(vertices))

    monkeypatch.setitem(sys.modules, "open3d", SimpleNamespace(
        utility=SimpleNamespace(Vector3dVector=np.asarray),
        geometry=SimpleNamespace(PointCloud=SimpleNamespace,
                                 TriangleMesh=SimpleNamespace(create_from_point_cloud_poisson=poisson))))
    points, normals = sphere(200, np.random.default_rng(1))
    utm = points * 10 + [512345.0, 4123456.0, 250.0]
    vertices, _, _ = poisson_reconstruct(utm, normals)
    np.testing.assert_allclose(vertices, utm, rtol=0, atol=1e-4)


def test_poisson_reconstructs_a_sphere_and_trims(tmp_path):
    pytest.importorskip("open3d")
    points, normals = sphere(4000, np.random.default_rng(1))
    vertices, faces, densities = poisson_reconstruct(points, normals, depth=6)
    radius = np.linalg.norm(vertices, axis=1)
    assert len(faces) > 1000 and len(densities) == len(vertices)
    assert abs(np.median(radius) - 1.0) < 0.02
    trimmed, trimmed_faces, _ = poisson_reconstruct(points, normals, depth=6, trim_quantile=0.2)
    assert len(trimmed) < len(vertices) and trimmed_faces.max() < len(trimmed)
    path = tmp_path / "sphere.ply"
    write_mesh(path, vertices, faces)
    back_vertices, back_faces = read_mesh(path)
    np.testing.assert_allclose(back_vertices, vertices, atol=1e-6)
    np.testing.assert_array_equal(back_faces, faces)
    with pytest.raises(FileExistsError):
        write_mesh(path, vertices, faces)


def _hull_mesh(n=600):
    points, _ = sphere(n, np.random.default_rng(2))
    return points, ConvexHull(points).simplices.astype(np.int64)



def test_meshes_keep_georeferenced_vertices(tmp_path):
    """A mesh of a UTM scan keeps its vertices (double properties, as write_point_cloud does);
    float32 would move them by up to 0.25 m. Meshes that float32 holds stay float."""
    vertices, faces = _hull_mesh()
    utm = vertices * 2 + [512345.0, 4123456.0, 250.0]
    write_mesh(tmp_path / "utm.ply", utm, faces)
    back_vertices, back_faces = read_mesh(tmp_path / "utm.ply")
    np.testing.assert_array_equal(back_vertices, utm)
    np.testing.assert_array_equal(back_faces, faces)
    write_mesh(tmp_path / "small.ply", vertices.astype(np.float32), faces)
    assert b"property float x" in open(tmp_path / "small.ply", "rb").read(200)


def test_off_meshes_need_no_open3d(tmp_path):
    """`render --mesh ball.off` sent every non-PLY mesh to Open3D ("Poisson reconstruction needs
    Open3D"), though msecnet.data.mesh reads OFF and OBJ itself."""
    vertices, faces = _hull_mesh(200)
    rows = [f"{x!r} {y!r} {z!r}" for x, y, z in vertices.tolist()] + [f"3 {a} {b} {c}" for a, b, c in faces]
    (tmp_path / "ball.off").write_text(f"OFF\n{len(vertices)} {len(faces)} 0\n" + "\n".join(rows) + "\n")
    back_vertices, back_faces = read_mesh(tmp_path / "ball.off")
    np.testing.assert_array_equal(back_vertices, vertices)
    np.testing.assert_array_equal(back_faces, faces)

def test_vertex_clustering_bounds_the_face_count():
    vertices, faces = _hull_mesh(3000)
    small_vertices, small_faces = cluster_vertices(vertices, faces, max_faces=1000)
    assert 100 < len(small_faces) <= 1000 and small_faces.max() < len(small_vertices)


def _is_png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n" and os.path.getsize(path) > 10_000


def test_render_writes_pictures(tmp_path):
    pytest.importorskip("matplotlib")
    from msecnet.surface import render

    points, normals = sphere(5000, np.random.default_rng(3))
    render.render_normals(tmp_path / "normals.png", points, normals)
    noisy = normals + np.random.default_rng(4).normal(scale=0.1, size=normals.shape)
    rmse = render.render_error(tmp_path / "error.png", points, noisy, normals)
    assert 3.0 < rmse < 15.0
    vertices, faces = _hull_mesh()
    render.render_mesh(tmp_path / "mesh.png", vertices, faces, up="z")
    for name in ("normals.png", "error.png", "mesh.png"):
        assert _is_png(tmp_path / name), name



@pytest.mark.parametrize("n,copies", [(3000, 1), (100000, 1), (3000, 2)])
def test_point_renders_hide_the_far_side(n, copies):
    """A sphere's back half coloured apart from its front: the splats must cover the front, so little of
    the back shows (the silhouette's rim aside). Splats sized by counting pixel-sized voxels stayed 1-2
    pixels wide, and a 3 000-point render showed about as much back as front; copies of each point
    (1e-6 apart) must not shrink them again."""
    from msecnet.surface import render
    points, _ = sphere(n, np.random.default_rng(0))
    points = np.concatenate([points + 1e-6 * i for i in range(copies)])
    view = (20, 30)
    front = points @ render._camera(view)[0] > 0
    colors = np.where(front[:, None], [[1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    shown = {}
    ax = SimpleNamespace(imshow=lambda image, **_: shown.update(image=image.reshape(-1, 3)), set_axis_off=lambda: None)
    render._draw_cloud(ax, points, colors, view)
    back, near = (np.all(shown["image"] == c, axis=1).sum() for c in ([0, 0, 1], [1, 0, 0]))
    assert back < 0.05 * near, (back, near)


def test_render_writes_like_the_other_writers(tmp_path, monkeypatch):
    """Pictures went straight to savefig: a missing folder failed after the drawing ("[Errno 2] No
    such file or directory", where orient and reconstruct make it), and an interrupted save left a
    truncated PNG that blocked the rerun without --overwrite. They are written atomically now."""
    pytest.importorskip("matplotlib")
    from matplotlib.figure import Figure

    from msecnet.surface import render

    points, normals = sphere(500, np.random.default_rng(3))
    render.render_normals(tmp_path / "new" / "normals.png", points, normals)
    assert _is_png(tmp_path / "new" / "normals.png")

    def interrupted(self, f, **kwargs):
        f.write(b"\x89PNG\r\n\x1a\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(Figure, "savefig", interrupted)
    with pytest.raises(KeyboardInterrupt):
        render.render_normals(tmp_path / "cut.png", points, normals)
    assert os.listdir(tmp_path) == ["new"]


@pytest.mark.parametrize("vmax", [0.0, -5.0, float("nan"), float("inf")])
def test_render_error_needs_a_positive_finite_scale(tmp_path, vmax):
    from msecnet.surface import render

    points, normals = sphere(50, np.random.default_rng(3))
    with pytest.raises(ValueError, match=r"vmax \(--max-error\) must be a positive, finite number of degrees"):
        render.render_error(tmp_path / "error.png", points, normals, normals, vmax=vmax)
    assert not os.path.exists(tmp_path / "error.png")

def test_cli_orient_then_render(tmp_path, capsys):
    rng = np.random.default_rng(5)
    points, outward = sphere(1000, rng)
    source = tmp_path / "cloud.ply"
    write_point_cloud(source, points, random_flips(outward, rng))
    out = tmp_path / "oriented.ply"
    assert cli.main(["orient", str(source), "-o", str(out)]) == 0
    read_points, oriented = read_point_cloud(out)
    assert np.all(np.einsum("ij,ij->i", oriented, read_points) > 0)

    assert cli.main(["orient", str(source), "-o", str(source), "--overwrite"]) == 2
    assert "is an input" in capsys.readouterr().err
    write_point_cloud(tmp_path / "bare.ply", points)
    assert cli.main(["orient", str(tmp_path / "bare.ply"), "-o", str(tmp_path / "x.ply")]) == 2
    assert "has no normals; pass --normals FILE" in capsys.readouterr().err

    if pytest.importorskip("matplotlib"):
        picture = tmp_path / "oriented.png"
        assert cli.main(["render", str(out), "-o", str(picture), "--ground-truth", str(out)]) == 0
        assert "RMSE 0.00" in capsys.readouterr().out and _is_png(picture)


@pytest.mark.parametrize("options, unused", [(["--max-error", "30"], "--max-error"),
                                             (["--oriented-error"], "--oriented-error"),
                                             (["--mesh", "--normals", "x.normals"], "--normals"),
                                             (["--mesh", "--ground-truth", "x.normals"], "--ground-truth")])
def test_cli_render_refuses_options_it_would_ignore(tmp_path, capsys, options, unused):
    """--max-error and --oriented-error shape the error picture of --ground-truth, --normals and
    --ground-truth a cloud's picture; elsewhere they were accepted and ignored."""
    source = tmp_path / "cloud.ply"
    write_point_cloud(source, *sphere(100, np.random.default_rng(0)))
    assert cli.main(["render", str(source), "-o", str(tmp_path / "x.png"), *options]) == 2
    assert f"{unused} " in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "x.png")


@pytest.mark.parametrize("length", [1e-3, 1e-30])
def test_cli_orient_writes_unit_normals(tmp_path, length):
    """Normals of any length are oriented (only their signs matter), but `orient` wrote them back
    at that length, and a .txt or .npy table whose columns 4-6 are not unit vectors reads back as a
    cloud without normals ("has no normals; pass --normals FILE"). 1e-30: its float32 square is 0,
    so the rescaling runs in float64."""
    rng = np.random.default_rng(7)
    points, outward = sphere(300, rng)
    write_point_cloud(tmp_path / "cloud.xyz", points)
    np.savetxt(tmp_path / "short.normals", random_flips(outward, rng) * length)
    out = tmp_path / "oriented.txt"
    assert cli.main(["orient", str(tmp_path / "cloud.xyz"), "--normals", str(tmp_path / "short.normals"),
                     "-o", str(out)]) == 0
    _, oriented = read_point_cloud(out)
    np.testing.assert_allclose(oriented, outward, atol=1e-6)


@pytest.mark.parametrize("ext", [".npy", ".npz"])
def test_cli_normals_from_a_numpy_array(tmp_path, ext):
    """--normals normals.npy holding the (n, 3) array that numpy.save writes, or a .npz holding only
    an array 'normals', was read as a cloud without normals ("holds no normals", "needs an array
    named 'points'")."""
    rng = np.random.default_rng(8)
    points, outward = sphere(300, rng)
    write_point_cloud(tmp_path / "cloud.xyz", points)
    flipped = random_flips(outward, rng).astype(np.float32)
    normals = tmp_path / f"normals{ext}"
    np.save(normals, flipped) if ext == ".npy" else np.savez(normals, normals=flipped)
    out = tmp_path / "oriented.ply"
    assert cli.main(["orient", str(tmp_path / "cloud.xyz"), "--normals", str(normals), "-o", str(out)]) == 0
    np.testing.assert_allclose(read_point_cloud(out)[1], outward, atol=1e-6)
    np.save(tmp_path / "short.npy", outward[:-1])
    assert cli.main(["orient", str(tmp_path / "cloud.xyz"), "--normals", str(tmp_path / "short.npy"),
                     "-o", str(tmp_path / "x.ply")]) == 2


def test_cli_normals_from_a_text_cloud(tmp_path):
    """--normals naming a text cloud with normals (x y z nx ny nz .txt, or the .xyz + .normals pair
    that predict writes) read its first three columns, the coordinates, as normals; a .xyz without
    normals was taken the same way. Now its normals are read, or it is refused."""
    rng = np.random.default_rng(9)
    points, outward = sphere(300, rng)
    points = 2 * points + 5  # coordinates far from the normals, so reading them as normals shows
    write_point_cloud(tmp_path / "cloud.xyz", points)
    flipped = random_flips(outward, rng)
    for name in ("with_normals.txt", "with_normals.xyz"):
        write_point_cloud(tmp_path / name, points, flipped)
        out = tmp_path / f"oriented_{name}.ply"
        assert cli.main(["orient", str(tmp_path / "cloud.xyz"), "--normals", str(tmp_path / name), "-o", str(out)]) == 0
        np.testing.assert_allclose(read_point_cloud(out)[1], outward, atol=1e-6)
    with pytest.raises(CloudFormatError, match="holds no normals.*sibling .normals"):
        read_normals(tmp_path / "cloud.xyz", len(points))
    np.savetxt(tmp_path / "xyzrgb.txt", np.hstack([points, rng.uniform(0, 255, (len(points), 3))]))
    with pytest.warns(UserWarning, match="not unit vectors"), pytest.raises(CloudFormatError, match="holds no normals"):
        read_normals(tmp_path / "xyzrgb.txt", len(points))
    np.savetxt(tmp_path / "coordinates.txt", points)  # a 3-column table is normals, but these are not unit
    with pytest.warns(UserWarning, match="not unit vectors .*if these are a cloud's coordinates"):
        read_normals(tmp_path / "coordinates.txt", len(points))
    np.savetxt(tmp_path / "normals.dat", flipped)  # a plain table under any other name
    np.testing.assert_allclose(read_normals(tmp_path / "normals.dat", len(points)), flipped, atol=1e-6)
    np.savetxt(tmp_path / "four.txt", np.hstack([flipped, np.ones((len(points), 1))]))
    with pytest.raises(CloudFormatError, match="a table of normals has 3 columns .* got float64 \\(300, 4\\)"):
        read_normals(tmp_path / "four.txt", len(points))
    (tmp_path / "folder.normals").mkdir()
    with pytest.raises(FileNotFoundError, match="folder.normals is a folder; give a file"):
        read_normals(tmp_path / "folder.normals", len(points))


@pytest.mark.parametrize("kind,expected", [("oriented", None), ("flipped at random", "not consistently oriented"),
                                           ("inward", "point inward")])
def test_reconstruct_warns_of_normals_poisson_would_get_wrong(kind, expected, capsys):
    from msecnet.surface.commands import _warn_if_unoriented
    rng = np.random.default_rng(3)
    points, outward = sphere(3000, rng)
    normals = {"oriented": outward, "flipped at random": random_flips(outward, rng), "inward": -outward}[kind]
    _warn_if_unoriented(points, normals, k=10)
    err = capsys.readouterr().err
    assert (expected is None and err == "") or (expected is not None and expected in err and "--orient" in err)


def test_cli_reconstruct(tmp_path, capsys):
    pytest.importorskip("open3d")
    points, outward = sphere(3000, np.random.default_rng(6))
    source = tmp_path / "cloud.ply"
    write_point_cloud(source, points, outward)
    mesh = tmp_path / "mesh.ply"
    assert cli.main(["reconstruct", str(source), "-o", str(mesh), "--depth", "6", "--trim", "0.05"]) == 0
    vertices, faces = read_mesh(mesh)
    assert len(faces) > 1000 and abs(np.median(np.linalg.norm(vertices, axis=1)) - 1.0) < 0.02

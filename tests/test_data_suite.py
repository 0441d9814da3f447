"""Meshes, PCPNet's sampling recipe, the PCPNet-like suite (plan, variants, seeds, checksums) and
`msecnet data sample` against the official bunny100k."""
import hashlib
import io as pyio
import os
import tarfile

import numpy as np
import pytest

from msecnet import io
from msecnet.cli import main
from msecnet.data import mesh, suite


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


# --------------------------------------------------------------------------------------- meshes
def test_read_off_obj_ply(tmp_path):
    (tmp_path / "q.off").write_text("OFF\n# a unit square as one quad\n4 1 0\n\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n"
                                    "4 0 1 2 3 255 0 0\n")
    v, f = mesh.read_mesh(tmp_path / "q.off")
    assert v.shape == (4, 3) and f.tolist() == [[0, 1, 2], [0, 2, 3]]
    (tmp_path / "q.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1 4//1\n")
    v2, f2 = mesh.read_mesh(tmp_path / "q.obj")
    np.testing.assert_array_equal(v2, v)
    assert f2.tolist() == f.tolist()
    (tmp_path / "q.ply").write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                    "end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    v3, f3 = mesh.read_mesh(tmp_path / "q.ply")
    assert f3.tolist() == f.tolist()


def test_mesh_errors_name_file_and_line(tmp_path):
    (tmp_path / "b.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n1 x 0\n3 0 1 2\n")
    with pytest.raises(io.CloudFormatError, match=r"b\.off, line 5"):
        mesh.read_mesh(tmp_path / "b.off")
    (tmp_path / "c.off").write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n1 1 0\n3 0 1 7\n")
    with pytest.raises(io.CloudFormatError, match="face indices"):
        mesh.read_mesh(tmp_path / "c.off")
    (tmp_path / "d.obj").write_text("v 0 0\n")
    with pytest.raises(io.CloudFormatError, match=r"d\.obj, line 1"):
        mesh.read_mesh(tmp_path / "d.obj")


def test_sampling_is_area_weighted_with_face_normals():
    # two triangles of area 1 (z = 0 plane) and 3 (x = 0 plane)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 0], [0, 3, 0], [0, 0, 2.0]])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    rng = np.random.Generator(np.random.PCG64(3))
    p, n, face = mesh.sample_faces(v, f, 40000, rng)
    assert abs(np.mean(face == 1) - 0.75) < 0.01
    np.testing.assert_allclose(np.abs(n[face == 0]), [[0, 0, 1]] * int((face == 0).sum()))
    np.testing.assert_allclose(p[face == 0][:, 2], 0)
    inside = p[face == 0]
    assert (inside[:, 0] >= 0).all() and (inside[:, 0] / 1 + inside[:, 1] / 2 <= 1 + 1e-12).all()
    # uniform inside a triangle: the share in the half nearer vertex 0 (by x + y/2 < 1/sqrt(2)) is 1/2
    assert abs(np.mean(inside[:, 0] + inside[:, 1] / 2 < 1 / np.sqrt(2)) - 0.5) < 0.02


# ------------------------------------------------------------------------------ analytic shapes
@pytest.mark.parametrize("name", sorted(suite.ANALYTIC_SHAPES))
def test_analytic_shapes_exact_normals(name):
    rng = np.random.Generator(np.random.PCG64(11))
    p, n = mesh.sample_with_density(suite.ANALYTIC_SHAPES[name], 4000, rng)
    assert p.shape == (4000, 3) and n.shape == (4000, 3)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-12)
    if name == "sphere_analytic":
        np.testing.assert_allclose(np.linalg.norm(p, axis=1), 1, atol=1e-12)
        np.testing.assert_allclose(n, p, atol=1e-12)
    elif name == "torus_analytic":
        ring = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
        np.testing.assert_allclose((ring - 1.0) ** 2 + p[:, 2] ** 2, 0.35 ** 2, atol=1e-12)
        grad = np.stack([p[:, 0] * (ring - 1) / ring, p[:, 1] * (ring - 1) / ring, p[:, 2]], 1)
        np.testing.assert_allclose(np.cross(grad, n), 0, atol=1e-12)
    elif name == "sheet_analytic":
        np.testing.assert_allclose(p[:, 2], 0.15 * np.sin(2 * p[:, 0]) * np.cos(3 * p[:, 1]), atol=1e-12)
        eps = 1e-6  # the normal is perpendicular to the surface's tangents (finite differences)
        tx = np.stack([np.full(len(p), eps), np.zeros(len(p)),
                       0.15 * (np.sin(2 * (p[:, 0] + eps)) - np.sin(2 * p[:, 0])) * np.cos(3 * p[:, 1])], 1)
        assert np.abs((tx * n).sum(1)).max() < 1e-9
    elif name == "cylinder_analytic":
        side = np.abs(n[:, 2]) < 0.5
        np.testing.assert_allclose(np.hypot(p[side, 0], p[side, 1]), 0.5, atol=1e-12)
        np.testing.assert_allclose(np.abs(p[~side, 2]), 1.0, atol=1e-12)
        area_share = (2 * np.pi * 0.5 * 2) / (2 * np.pi * 0.5 * 2 + 2 * np.pi * 0.25)
        assert abs(side.mean() - area_share) < 0.03
    else:  # piecewise planar: each sample lies on the plane of its normal through some face
        offsets = np.round((p * n).sum(1), 9)
        assert len(np.unique(offsets)) <= (20 if name == "icosahedron_analytic" else 18)


def test_noise_and_density_variants():
    source = suite.analytic_source("icosahedron_analytic")
    rng = np.random.Generator(np.random.PCG64(2))
    clean, n0 = suite.make_variant(*source, "", 20000, np.random.Generator(np.random.PCG64(2)))
    noisy, n1 = suite.make_variant(*source, "_noise_white_5.00e-02", 20000, rng)
    np.testing.assert_array_equal(n0, n1)  # same stream: the pre-noise cloud and its normals agree
    offset = noisy - clean
    side = (clean.max(0) - clean.min(0)).max()
    assert np.abs(offset).max() <= 0.025 * side + 1e-12  # uniform U(-X/2, X/2) * L
    assert abs(offset.std() - 0.05 * side / np.sqrt(12)) < 0.02 * 0.05 * side
    lo, hi = source[1]
    axis = int(np.argmax(hi - lo))
    for suffix, ratio in (("_ddist_minmax", 1 / suite.RHO_MIN), ("_ddist_minmax_layers", 1 / suite.RHO_MIN)):
        p, _ = suite.make_variant(*source, suffix, 20000, rng)
        t = (p[:, axis] - lo[axis]) / (hi[axis] - lo[axis])
        if suffix == "_ddist_minmax":
            # density ratio between the ends of the axis, relative to the clean cloud's
            c = (clean[:, axis] - lo[axis]) / (hi[axis] - lo[axis])
            near, far = np.mean(t < 0.25) / np.mean(c < 0.25), np.mean(t > 0.75) / np.mean(c > 0.75)
            assert near > 2.5 * far
        else:
            slab = np.minimum((t * suite.STRIPE_SLABS).astype(int), suite.STRIPE_SLABS - 1)
            cs = np.minimum((((clean[:, axis] - lo[axis]) / (hi[axis] - lo[axis])) * suite.STRIPE_SLABS).astype(int),
                            suite.STRIPE_SLABS - 1)
            dense = np.mean(slab % 2 == 0) / np.mean(cs % 2 == 0)
            sparse = np.mean(slab % 2 == 1) / np.mean(cs % 2 == 1)
            assert 0.6 * ratio < dense / sparse < 1.5 * ratio


# ------------------------------------------------------------------------------------ the suite
def test_suite_plan_matches_data_md():
    clouds, lists = suite.suite_plan()
    assert [len(lists[n]) for n, _ in suite.TEST_LISTS] == [19, 19, 19, 19, 14, 14]
    assert len(lists["testset_all"]) == 104 and len(lists["trainingset_whitenoise"]) == 32
    assert len(lists["validationset_whitenoise"]) == 32
    shapes = lambda names: {c[1] for c in clouds if c[0] in names}  # noqa: E731
    train, val, test = shapes(lists["trainingset_whitenoise"]), shapes(lists["validationset_whitenoise"]), \
        shapes(lists["testset_all"])
    assert len(train) == 8 and len(test) == 19 and not (train | val) & test
    assert {s[:-len(suite.VALIDATION_TAG)] for s in val} == train
    names = [c[0] for c in clouds]
    assert len(set(names)) == len(names) and len({suite.cloud_seed(n) for n in names}) == len(names)
    assert "armadillo100k_noise_white_1.00e-02" in names and "bull100k_ddist_minmax_layers" in names


def test_make_suite_small_is_deterministic_and_resumes(tmp_path):
    kwargs = dict(n_points=3000, n_eval=500, jobs=1, shapes=["sphere_analytic", "boxunion_analytic"],
                  show_progress=False)
    m1 = suite.make_suite(str(tmp_path / "a"), **kwargs)
    m2 = suite.make_suite(str(tmp_path / "b"), **kwargs)
    assert m1["clouds"] == m2["clouds"] and len(m1["clouds"]) == 12
    assert m1["recipe"]["rho_min"] == 0.1 and m1["recipe"]["stripe_slabs"] == 8
    a = tmp_path / "a"
    assert (a / "list" / "testset_no_noise.txt").read_bytes() == b"sphere_analytic3k\r\n"
    assert not (a / "list" / "testset_vardensity_striped.txt").exists()  # no mesh shapes asked for
    shape = io.read_pcpnet_shape(str(a), "boxunion_analytic_val3k_noise_white_1.00e-01")
    assert shape.points.shape == (3000, 3) and shape.pidx.shape == (500,)
    assert "PCPNet-like" in (a / "README.md").read_text()
    entry = m1["clouds"]["sphere_analytic3k"]
    assert entry["files"]["sphere_analytic3k.xyz"] == _sha(a / "sphere_analytic3k.xyz")
    again = suite.make_suite(str(a), **kwargs)
    assert again["generated_now"] == 0 and again["clouds"] == m1["clouds"]



def test_make_suite_for_more_shapes_keeps_the_shapes_already_there(tmp_path):
    # a second call with --shapes used to rewrite the lists and suite.json with its own shapes only
    kwargs = dict(n_points=2000, n_eval=100, jobs=1, show_progress=False)
    first = suite.make_suite(str(tmp_path), shapes=["sphere_analytic"], **kwargs)
    second = suite.make_suite(str(tmp_path), shapes=["torus_analytic"], **kwargs)
    assert second["generated_now"] == 4
    assert io.read_list(str(tmp_path / "list" / "testset_no_noise.txt")) == ["sphere_analytic2k", "torus_analytic2k"]
    assert second["lists"]["testset_all"] == 8 and len(second["clouds"]) == 8
    assert second["clouds"]["sphere_analytic2k"] == first["clouds"]["sphere_analytic2k"]
    again = suite.make_suite(str(tmp_path), shapes=["sphere_analytic"], overwrite=True, **kwargs)
    assert again["generated_now"] == 4 and again["clouds"] == second["clouds"]  # same seeds, same files
    os.remove(tmp_path / "torus_analytic2k.pidx")                               # no longer all there
    assert "torus_analytic2k" not in suite.make_suite(str(tmp_path), shapes=["sphere_analytic"], **kwargs)["clouds"]


@pytest.mark.parametrize("damaged", [b'{"recipe": ', b"\xff\xfe garbage", b'{"recipe": null}', b"[]",
                                     b'{"clouds": [], "meshes": 3}'])
def test_a_damaged_suite_json_is_rewritten(tmp_path, damaged):
    kwargs = dict(n_points=1000, n_eval=100, jobs=1, shapes=["sphere_analytic"], show_progress=False)
    first = suite.make_suite(str(tmp_path), **kwargs)
    (tmp_path / "suite.json").write_bytes(damaged)
    again = suite.make_suite(str(tmp_path), **kwargs)
    assert again["generated_now"] == 0 and again["clouds"] == first["clouds"]


def test_make_suite_refuses_a_folder_of_another_size(tmp_path):
    """A second call with another --points rewrote the lists and suite.json to name only its clouds,
    leaving the first ones on disk and unlisted."""
    kwargs = dict(n_eval=100, jobs=1, shapes=["sphere_analytic"], show_progress=False)
    suite.make_suite(str(tmp_path), n_points=2000, **kwargs)
    with pytest.raises(FileExistsError, match="2000 points per cloud.*--overwrite"):
        suite.make_suite(str(tmp_path), n_points=1000, **kwargs)
    assert io.read_list(str(tmp_path / "list" / "testset_no_noise.txt")) == ["sphere_analytic2k"]
    replaced = suite.make_suite(str(tmp_path), n_points=1000, overwrite=True, **kwargs)
    assert replaced["recipe"]["points_per_cloud"] == 1000 and "sphere_analytic1k" in replaced["clouds"]

# sha256 of clouds of the real-size suite: any change to the recipe, the seeds or the writers shows here
PINNED = {
    "torus_analytic100k_noise_white_1.00e-02": (
        "torus_analytic", "_noise_white_1.00e-02",
        {".xyz": "2a0a1836c7b8abb7618631bf7b75391b1b16a2d5e42156796f54b3a8c7b880df",
         ".normals": "e38adbdf794de2bda3ab7bd340cda5db3254f4bea106ac0a4920701a6e828fc6",
         ".pidx": "6734ef97c5dc4e5d5f3831c64d519d955fc884cb85e825f6eb18bbeef95b9aaf"}),
    "couplingdown100k_ddist_minmax_layers": (
        "couplingdown", "_ddist_minmax_layers",
        {".xyz": "bc27176baca88b97d6617a5b221131ee86dd764ac6ea7934587769b77fd5402e",
         ".normals": "e58d771936547349ad9923909245e8e9a5d7b5fe9544cc2a83ee362627e8b013",
         ".pidx": "972156aad001407bec418e8494d730e95f5fa9ceb7a76b94640bb39a15849d97"}),
}


@pytest.mark.parametrize("name", sorted(PINNED))
def test_regenerated_cloud_checksum(tmp_path, name):
    shape, suffix, digests = PINNED[name]
    mesh_path = None
    if shape not in suite.ANALYTIC_SHAPES:
        mesh_path = os.path.join(suite.default_cache_dir(), "meshes", shape + ".off")
        if not os.path.isfile(mesh_path):
            pytest.skip(f"the CGAL mesh cache ({mesh_path}) is absent; `msecnet data fetch-meshes` fills it")
        assert suite.file_sha256(mesh_path) == suite.CGAL_MESH_SHA256[shape]
    suite._generate_one((name, shape, suffix, str(tmp_path), mesh_path, 100_000, 5_000, False))
    for ext, digest in digests.items():
        assert _sha(tmp_path / (name + ext)) == digest, ext


def test_extract_meshes_from_a_debian_package(tmp_path):
    """The .deb layout: ar archive > data.tar.xz > usr/share/doc/libcgal-dev/data.tar.gz > data/meshes."""
    off = b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"
    inner = pyio.BytesIO()
    with tarfile.open(fileobj=inner, mode="w:gz") as t:
        for name in ("data/meshes/bull.off", "data/meshes/other.off"):
            info = tarfile.TarInfo(name)
            info.size = len(off)
            t.addfile(info, pyio.BytesIO(off))
    outer = pyio.BytesIO()
    with tarfile.open(fileobj=outer, mode="w:xz") as t:
        info = tarfile.TarInfo("./" + suite.CGAL_DATA_MEMBER)
        info.size = len(inner.getvalue())
        t.addfile(info, pyio.BytesIO(inner.getvalue()))

    def ar_member(name, data):
        head = f"{name + '/':<16}{0:<12}{0:<6}{0:<6}{'100644':<8}{len(data):<10}`\n".encode()
        return head + data + (b"\n" if len(data) % 2 else b"")

    deb = b"!<arch>\n" + ar_member("debian-binary", b"2.0\n") + ar_member("data.tar.xz", outer.getvalue())
    (tmp_path / "x.deb").write_bytes(deb)
    suite.extract_cgal_meshes(str(tmp_path / "x.deb"), str(tmp_path / "m"), ["bull"])
    assert (tmp_path / "m" / "bull.off").read_bytes() == off
    assert not (tmp_path / "m" / "other.off").exists()
    with pytest.raises(RuntimeError, match="lacks the meshes knot2"):
        suite.extract_cgal_meshes(str(tmp_path / "x.deb"), str(tmp_path / "m"), ["knot2"])


# ------------------------------------------------------------------------------- a user's mesh
def _grid_tv(a, b, cells=8):
    lo, hi = np.minimum(a.min(0), b.min(0)), np.maximum(a.max(0), b.max(0))

    def hist(x):
        c = np.clip(((x - lo) / (hi - lo) * cells).astype(int), 0, cells - 1)
        return np.bincount((c[:, 0] * cells + c[:, 1]) * cells + c[:, 2], minlength=cells ** 3) / len(x)

    return 0.5 * np.abs(hist(a) - hist(b)).sum()


def test_sample_bunny_like_official(shared_dir, tmp_path):
    """`msecnet data sample` on the exact Stanford bunny mesh, mapped as bunny100k was
    (20 * mesh + (0, -1, 0)), is distributed like the official bunny100k."""
    from scipy.spatial import cKDTree
    obj = os.path.join(shared_dir, "data", "meshes", "stanford-bunny.obj")
    v, f = mesh.read_mesh(obj)
    (tmp_path / "bunny.off").write_text(f"OFF\n{len(v)} {len(f)} 0\n" + io.format_rows(20 * v + [0, -1, 0], "%.9f")
                                        + io.format_rows(np.c_[np.full(len(f), 3), f], "%d"))
    assert main(["data", "sample", str(tmp_path / "bunny.off"), "-o", str(tmp_path / "out"),
                 "--variants", "clean"]) == 0
    ours = io.read_pcpnet_shape(str(tmp_path / "out"), "bunny")
    official = io.read_pcpnet_shape(os.path.join(shared_dir, "data", "pcpnet"), "bunny100k")
    assert ours.points.shape == official.points.shape and ours.pidx.shape == (5000,)
    span = official.points.max(0) - official.points.min(0)
    np.testing.assert_allclose(ours.points.min(0), official.points.min(0), atol=0.005 * span.max())
    np.testing.assert_allclose(ours.points.max(0), official.points.max(0), atol=0.005 * span.max())
    # spatial distribution: occupancy of an 8^3 grid; a face-uniform (not area-weighted) sampler,
    # drawn here as the control, is clearly further away
    tv = _grid_tv(ours.points, official.points)
    rng = np.random.Generator(np.random.PCG64(1))
    V = 20 * v + [0, -1, 0]
    w = rng.dirichlet([1, 1, 1], 100_000)
    control = (V[f[rng.integers(0, len(f), 100_000)]] * w[:, :, None]).sum(1)
    assert tv < 0.045 < _grid_tv(control, official.points)
    # local agreement: official points sit as close to our samples as our own samples do, and the
    # nearest sample's face normal matches the official normal
    tree = cKDTree(ours.points)
    d_off, i = tree.query(official.points[:20000])
    fresh = suite.make_cloud(suite.mesh_source(V, f), "", 100_000, 0, 123)[0]
    d_own, _ = tree.query(fresh[:20000])
    assert d_off.mean() < 1.2 * d_own.mean()
    cos = np.abs((ours.normals[i] * official.normals[:20000]).sum(1))
    assert np.median(np.degrees(np.arccos(np.clip(cos, 0, 1)))) < 1.0


def _icosahedron_off(path):
    v, f = suite.icosahedron_mesh()
    path.write_text(f"OFF\n{len(v)} {len(f)} 0\n" + io.format_rows(v, "%.9f") + io.format_rows(np.c_[np.full(len(f), 3), f], "%d"))
    return str(path)


def test_sample_adds_variants_to_the_mesh_list(tmp_path):
    # the list used to hold only the variants of the latest call, though the others were still there
    off, out = _icosahedron_off(tmp_path / "ico.off"), str(tmp_path / "out")
    args = ["data", "sample", off, "-o", out, "--points", "800"]
    assert main(args + ["--variants", "clean"]) == 0
    assert main(args + ["--variants", "gradient"]) == 0
    assert main(args + ["--variants", "clean", "--overwrite"]) == 0
    assert io.read_list(os.path.join(out, "list", "ico.txt")) == ["ico", "ico_ddist_minmax"]
    # a variant named twice is sampled once (it used to be written twice, then refused as existing)
    twice = str(tmp_path / "twice")
    assert main(["data", "sample", off, "-o", twice, "--points", "800", "--variants", "clean", "clean"]) == 0
    assert io.read_list(os.path.join(twice, "list", "ico.txt")) == ["ico"]


def test_sample_refuses_existing_clouds_before_writing_any(tmp_path, capsys):
    # it used to write the noise clouds first and then stop at the existing clean one
    off, out = _icosahedron_off(tmp_path / "ico.off"), str(tmp_path / "out")
    args = ["data", "sample", off, "-o", out, "--points", "800"]
    assert main(args + ["--variants", "clean"]) == 0
    assert main(args + ["--variants", "noise", "clean"]) == 2
    assert f"{os.path.join(out, 'ico.xyz')} already exists; pass --overwrite" in capsys.readouterr().err
    assert sorted(os.listdir(out)) == ["ico.normals", "ico.pidx", "ico.xyz", "list"]


@pytest.mark.parametrize("command, option, value", [("make-suite", "--points", "0"), ("make-suite", "--points", "-5"),
                                                    ("make-suite", "--jobs", "0"), ("sample", "--points", "0")])
def test_data_commands_refuse_non_positive_counts(tmp_path, capsys, command, option, value):
    # --points 0 used to fail with numpy's "zero-size array to reduction operation maximum"
    target = [_icosahedron_off(tmp_path / "ico.off"), "-o"] if command == "sample" else []
    shapes = ["--shapes", "sphere_analytic"] if command == "make-suite" else []  # never the CGAL download
    with pytest.raises(SystemExit):
        main(["data", command, *target, str(tmp_path / "out"), *shapes, option, value])
    assert f"argument {option}: expected a positive whole number, got '{value}'" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_make_suite_names_the_shapes_it_knows(tmp_path):
    with pytest.raises(ValueError, match=r"unknown suite shapes \['bunny'\]; choose from .*'bunny00'.*'torus_analytic'"):
        suite.make_suite(str(tmp_path), shapes=["bunny", "torus_analytic"], show_progress=False)
    assert not os.listdir(tmp_path)

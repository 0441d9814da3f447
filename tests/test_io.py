"""Point-cloud I/O, the PCPNet layout (on the genuine files too) and the pclouds.zip download
(against a loopback HTTP server serving a zip made here)."""
import http.server
import os
import socket
import threading
import warnings
import zipfile

import numpy as np
import pytest

from msecnet import io
from msecnet.data import pcpnet


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)).astype(np.float32)
    nrm = rng.normal(size=(n, 3))
    return p, (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)


def _interrupt_writes_of(monkeypatch, suffix):
    """Make io.atomic_write raise KeyboardInterrupt for files ending in `suffix` (a write cut short)."""
    real = io.atomic_write

    def interrupted(path, *args, **kwargs):
        if str(path).endswith(suffix):
            raise KeyboardInterrupt
        real(path, *args, **kwargs)

    monkeypatch.setattr(io, "atomic_write", interrupted)


# ------------------------------------------------------------------------------------ PCPNet layout
def test_pcpnet_shape_roundtrip_and_cache(tmp_path):
    p, n = _cloud()
    curv = np.random.default_rng(1).normal(size=(500, 2))
    pidx = np.array([4, 0, 99, 250])
    io.write_pcpnet_shape(tmp_path, "s", p, n, curv, pidx)
    shape = io.read_pcpnet_shape(tmp_path, "s")
    np.testing.assert_allclose(shape.points, p, atol=1e-6)
    np.testing.assert_allclose(shape.normals, n, atol=1e-6)
    np.testing.assert_allclose(shape.curv, curv, atol=1e-6)
    assert shape.pidx.tolist() == [4, 0, 99, 250]
    # decimal text is not float32 exactly: the points come as read_point_cloud gives them
    assert shape.points.dtype == io.read_point_cloud(tmp_path / "s.xyz")[0].dtype
    cache = tmp_path / "s.xyz.npy"
    assert cache.is_file()
    np.testing.assert_array_equal(np.load(cache), shape.points)
    # a text file newer than its cache wins
    io.write_pcpnet_shape(tmp_path, "s", p + 1, overwrite=True)
    os.utime(tmp_path / "s.xyz", (os.path.getmtime(cache) + 10,) * 2)
    np.testing.assert_allclose(io.read_pcpnet_shape(tmp_path, "s").points, p + 1, atol=1e-6)


def test_pcpnet_shape_keeps_georeferenced_coordinates(tmp_path):
    p, n = _cloud()
    utm = p + [5e5, 5e6, 100.0]  # float32 would round these to half a metre
    io.write_pcpnet_shape(tmp_path, "s", utm, n)
    for _ in range(2):  # from the text, then from its cache
        np.testing.assert_allclose(io.read_pcpnet_shape(tmp_path, "s").points, utm, rtol=0, atol=1e-6)
    np.save(tmp_path / "s.xyz.npy", utm.astype(np.float32))  # the rounded cache older versions wrote
    os.utime(tmp_path / "s.xyz.npy", ns=(os.stat(tmp_path / "s.xyz").st_mtime_ns,) * 2)
    np.testing.assert_allclose(io.read_pcpnet_shape(tmp_path, "s").points, utm, rtol=0, atol=1e-6)


def test_pcpnet_shape_is_written_whole_or_not_at_all(tmp_path, monkeypatch):
    p, n = _cloud(50)
    # one file of the cloud exists: refused before any file is written
    (tmp_path / "s.pidx").write_text("3\n")
    with pytest.raises(FileExistsError, match=r"s.pidx already exists"):
        io.write_pcpnet_shape(tmp_path, "s", p, n)
    assert sorted(os.listdir(tmp_path)) == ["s.pidx"]
    # replacing a cloud replaces all of it: an old .pidx must not pass for the new cloud's
    io.write_pcpnet_shape(tmp_path, "s", p, n, overwrite=True)
    assert io.read_pcpnet_shape(tmp_path, "s").pidx is None
    # an interrupted write leaves the old cloud or none, never new points with old (or no) normals
    _interrupt_writes_of(monkeypatch, ".normals")
    for folder, overwrite in ((tmp_path, True), (tmp_path / "new", False)):
        with pytest.raises(KeyboardInterrupt):
            io.write_pcpnet_shape(folder, "s", p + 1, n, overwrite=overwrite)
        with pytest.raises(FileNotFoundError, match="no such file"):
            io.read_pcpnet_shape(folder, "s")


@pytest.mark.parametrize("field, value, problem", [
    ("points", np.zeros((0, 3)), "non-empty"), ("points", np.zeros((5, 2)), r"\(n, 3\)"),
    ("points", np.full((5, 3), np.nan), "finite"), ("points", np.zeros((5, 3), dtype=complex), "finite real"),
    ("normals", np.zeros((4, 3)), "4 rows but points has 5"), ("normals", np.full((5, 3), np.inf), "finite"),
    ("curv", np.zeros((5, 3)), r"\(n, 2\)"), ("pidx", np.array([0, 5]), "below 5"),
    ("pidx", np.array([1, 1]), "distinct"), ("pidx", np.array([0.5]), "integer"), ("pidx", np.array([], int), "non-empty"),
])
def test_pcpnet_shape_refuses_what_it_could_not_read_back(tmp_path, field, value, problem):
    arrays = dict(points=np.zeros((5, 3)), normals=np.zeros((5, 3)), curv=np.zeros((5, 2)), pidx=np.array([0, 4]))
    arrays[field] = value
    with pytest.raises(ValueError, match=f"cloud 's': {field} .*{problem}"):
        io.write_pcpnet_shape(tmp_path, "s", **arrays)
    assert os.listdir(tmp_path) == []


def test_pcpnet_shape_takes_whole_number_indices_of_any_numeric_dtype(tmp_path):
    """read_index_file reads a float index that is a whole number; the writer refused float arrays
    (np.loadtxt of a .pidx gives float64) although they write and read back exactly."""
    p, n = _cloud(10)
    io.write_pcpnet_shape(tmp_path, "s", p, n, pidx=np.array([4.0, 0.0, 9.0]))
    assert io.read_pcpnet_shape(tmp_path, "s").pidx.tolist() == [4, 0, 9]
    for bad in (np.array([1.0, 2.5]), np.array([np.nan]), np.array([True, False])):
        with pytest.raises(ValueError, match="cloud 't': pidx .*integer"):
            io.write_pcpnet_shape(tmp_path, "t", p, n, pidx=bad)
    assert not list(tmp_path.glob("t.*"))


def test_writers_refuse_to_overwrite(tmp_path):
    p, _ = _cloud()
    io.write_point_cloud(tmp_path / "a.xyz", p)
    before = (tmp_path / "a.xyz").read_bytes()
    # the CLI reaches this refusal too (e.g. `data sample --variants clean clean`): both spellings
    with pytest.raises(FileExistsError, match=r"a.xyz already exists.*pass --overwrite, or overwrite=True in Python"):
        io.write_point_cloud(tmp_path / "a.xyz", p + 5)
    assert (tmp_path / "a.xyz").read_bytes() == before
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp")]


def test_an_xyz_pair_is_written_whole_and_no_old_normals_pass_for_a_new_cloud(tmp_path, monkeypatch):
    p, n = _cloud(50)
    io.write_point_cloud(tmp_path / "a.xyz", p, n)
    # an .xyz without normals over the pair: the old .normals must not be read back as its normals
    with pytest.raises(FileExistsError, match=r"a.xyz already exists"):
        io.write_point_cloud(tmp_path / "a.xyz", p)
    # other formats hold their own normals: a.xyz's sibling is neither read for them nor removed
    io.write_point_cloud(tmp_path / "a.ply", p)
    assert io.read_point_cloud(tmp_path / "a.ply")[1] is None
    np.testing.assert_array_equal(io.read_point_cloud(tmp_path / "a.xyz")[1], n)
    np.savetxt(tmp_path / "b.xyz", np.hstack([p, -n]))  # normals in the file win over a sibling's
    np.savetxt(tmp_path / "b.normals", n)
    np.testing.assert_allclose(io.read_point_cloud(tmp_path / "b.xyz")[1], -n, atol=1e-6)
    io.write_point_cloud(tmp_path / "a.xyz", p + 1, overwrite=True)
    assert io.read_point_cloud(tmp_path / "a.xyz")[1] is None and not (tmp_path / "a.normals").exists()
    # interrupted while replacing a pair: the old cloud or none, never old points with new normals
    io.write_point_cloud(tmp_path / "a.xyz", p, n, overwrite=True)
    _interrupt_writes_of(monkeypatch, ".xyz")
    with pytest.raises(KeyboardInterrupt):
        io.write_point_cloud(tmp_path / "a.xyz", p + 2, -n, overwrite=True)
    with pytest.raises(FileNotFoundError, match="no such file"):
        io.read_point_cloud(tmp_path / "a.xyz")


def test_a_cloud_without_normals_replacing_a_pair_never_leaves_the_old_points_without_theirs(tmp_path, monkeypatch):
    """The old .normals was removed before the new .xyz was written: an interrupted write left the
    old points without their normals (neither the old cloud, nor none, nor the new)."""
    p, n = _cloud(50)
    io.write_point_cloud(tmp_path / "a.xyz", p, n)
    _interrupt_writes_of(monkeypatch, "")  # every write
    with pytest.raises(KeyboardInterrupt):
        io.write_point_cloud(tmp_path / "a.xyz", p + 1, overwrite=True)
    monkeypatch.undo()
    if (tmp_path / "a.xyz").exists():  # the old cloud, whole
        got_p, got_n = io.read_point_cloud(tmp_path / "a.xyz")
        np.testing.assert_array_equal(got_p.astype(np.float32), p)
        np.testing.assert_array_equal(got_n, n)
    io.write_point_cloud(tmp_path / "a.xyz", p, n, overwrite=True)
    (tmp_path / "a.xyz").chmod(0o640)
    io.write_point_cloud(tmp_path / "a.xyz", p + 1, overwrite=True)
    got_p, got_n = io.read_point_cloud(tmp_path / "a.xyz")
    np.testing.assert_array_equal(got_p.astype(np.float32), p + 1)
    assert got_n is None and not (tmp_path / "a.normals").exists()
    assert (tmp_path / "a.xyz").stat().st_mode & 0o777 == 0o640  # a replaced cloud keeps its mode


def test_lists_crlf(tmp_path):
    io.write_list(tmp_path / "l.txt", ["a100k", "b100k_noise_white_1.00e-02"])
    assert (tmp_path / "l.txt").read_bytes() == b"a100k\r\nb100k_noise_white_1.00e-02\r\n"
    # a cloud named after its mesh file (`data sample Bäume.off`): UnicodeEncodeError once the clouds were written
    io.write_list(tmp_path / "u.txt", ["Bäume"])
    assert io.read_list(tmp_path / "u.txt") == ["Bäume"]
    (tmp_path / "m.txt").write_bytes(b"x\r\n\r\ny\n")
    assert io.read_list(tmp_path / "m.txt") == ["x", "y"]
    with pytest.raises(io.CloudFormatError, match="names no clouds"):
        (tmp_path / "e.txt").write_bytes(b"\r\n")
        io.read_list(tmp_path / "e.txt")


def test_malformed_text_names_file_and_line(tmp_path):
    path = tmp_path / "bad.xyz"
    path.write_text("0 0 0\n1 1 1\n2 x 2\n")
    with pytest.raises(io.CloudFormatError, match=r"bad\.xyz, line 3: field 2 is not a number"):
        io.read_point_cloud(path)
    path.write_text("0 0 0\n1 1\n")
    with pytest.raises(io.CloudFormatError, match=r"line 2"):
        io.read_point_cloud(path)
    path.write_text("0 0 0\nnan 1 1\n")
    with pytest.raises(io.CloudFormatError, match="NaN"):
        io.read_point_cloud(path)
    (tmp_path / "p.pidx").write_text("0\n5\n5\n")
    with pytest.raises(io.CloudFormatError, match="repeated"):
        io.read_index_file(tmp_path / "p.pidx")
    with pytest.raises(io.CloudFormatError, match="0-based"):
        io.read_index_file(tmp_path / "p.pidx", num_points=3)
    with pytest.raises(FileNotFoundError, match="missing.xyz"):
        io.read_point_cloud(tmp_path / "missing.xyz")


# ---------------------------------------------------------------------------------- general clouds
@pytest.mark.parametrize("ext", [".ply", ".xyz", ".txt", ".pts", ".npy", ".npz"])
@pytest.mark.parametrize("with_normals", [True, False])
def test_cloud_roundtrip(tmp_path, ext, with_normals):
    p, n = _cloud()
    io.write_point_cloud(tmp_path / ("c" + ext), p, n if with_normals else None)
    q, m = io.read_point_cloud(tmp_path / ("c" + ext))
    np.testing.assert_allclose(q, p, atol=1e-6)
    if with_normals:
        np.testing.assert_allclose(m, n, atol=1e-6)
    else:
        assert m is None


def test_normals_a_table_would_not_read_back_are_written_with_a_warning(tmp_path):
    # x y z and normals of length 2 in a .txt or .npy were written silently, then read back without normals
    p, n = _cloud(10)
    for name in ("a.txt", "a.npy"):
        with pytest.warns(UserWarning, match="not unit vectors .*write .ply, .npz or .xyz to keep them"):
            io.write_point_cloud(tmp_path / name, p, 2 * n)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("b.txt", "b.ply", "b.npz", "b.xyz"):
            io.write_point_cloud(tmp_path / name, p, 2 * n if name[-3:] in ("ply", "npz", "xyz") else n)


def test_write_ply_refuses_what_the_reader_would(tmp_path):
    # write_ply wrote NaN normals and empty clouds that read_point_cloud then refused, and met (n, 2)
    # normals or a short normals array with an IndexError or a broadcasting error
    p, n = _cloud(10)
    for points, normals, why in ((p, np.full((10, 3), np.nan), "point 0 has NaN or Inf normal"),
                                 (np.zeros((0, 3)), np.zeros((0, 3)), "holds no points"),
                                 (p, n[:, :2], r"normals have shape \(10, 2\)"),
                                 (p, n[:4], r"normals have shape \(4, 3\)")):
        with pytest.raises(io.CloudFormatError, match=why):
            io.write_ply(tmp_path / "x.ply", points, normals)
        assert not (tmp_path / "x.ply").exists()


def test_ply_ascii_and_big_endian(tmp_path):
    p, n = _cloud(50)
    io.write_ply(tmp_path / "a.ply", p, n, binary=False)
    q, m = io.read_point_cloud(tmp_path / "a.ply")
    np.testing.assert_allclose(q, p, atol=1e-6)
    np.testing.assert_allclose(m, n, atol=1e-6)
    # a big-endian file with extra properties (double coordinates, a colour) and a face list
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 50\nproperty double x\nproperty double y\n"
              "property double z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
              "end_header\n").encode()
    rec = np.zeros(50, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("r", "u1")])
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    face = np.array([3], ">u1").tobytes() + np.array([0, 1, 2], ">i4").tobytes()
    (tmp_path / "b.ply").write_bytes(header + rec.tobytes() + face)
    q, m = io.read_point_cloud(tmp_path / "b.ply")
    np.testing.assert_allclose(q, p, atol=1e-6)
    assert m is None


def test_ply_normals_named_as_pcl_writes_them(tmp_path):
    # normal_x normal_y normal_z (PCL's names) used to read as "has no normals"
    p, n = _cloud(20)
    io.write_ply(tmp_path / "a.ply", p, n, binary=False)
    text = (tmp_path / "a.ply").read_text()
    for axis in "xyz":
        text = text.replace(f"property double n{axis}\n", f"property double normal_{axis}\n")
        text = text.replace(f"property float n{axis}\n", f"property float normal_{axis}\n")
    assert "normal_z" in text
    (tmp_path / "pcl.ply").write_text(text)
    q, m = io.read_point_cloud(tmp_path / "pcl.ply")
    np.testing.assert_allclose(q, p, atol=1e-6)
    np.testing.assert_allclose(m, n, atol=1e-6)


@pytest.mark.parametrize("binary", [False, True])
def test_ply_float_lists(tmp_path, binary):
    """MeshLab writes texture coordinates as a list of floats beside each face's vertex indices: the
    ASCII reader refused the record ("malformed 'face' record"), the binary one truncated them to integers."""
    header = ("ply\nformat {} 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
              "element face 1\nproperty list uchar int vertex_indices\nproperty list uchar float texcoord\n"
              "end_header\n").format("binary_little_endian" if binary else "ascii").encode()
    if binary:
        body = np.eye(3, dtype="<f4").tobytes() + b"\x03" + np.arange(3, dtype="<i4").tobytes()
        body += b"\x02" + np.array([0.25, 0.75], dtype="<f4").tobytes()
    else:
        body = b"1 0 0\n0 1 0\n0 0 1\n3 0 1 2 2 0.25 0.75\n"
    (tmp_path / "t.ply").write_bytes(header + body)
    face = io.read_ply(tmp_path / "t.ply")["face"]
    assert face["vertex_indices"][0].tolist() == [0, 1, 2] and face["texcoord"][0].tolist() == [0.25, 0.75]
    np.testing.assert_array_equal(io.read_point_cloud(tmp_path / "t.ply")[0], np.eye(3))


def test_ply_errors(tmp_path):
    p, _ = _cloud(50)
    io.write_ply(tmp_path / "a.ply", p)
    data = (tmp_path / "a.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-30])
    with pytest.raises(io.CloudFormatError, match=r"t\.ply: the file ends inside element 'vertex'"):
        io.read_point_cloud(tmp_path / "t.ply")
    (tmp_path / "h.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n2\n")
    with pytest.raises(io.CloudFormatError, match="lacks properties y, z"):
        io.read_point_cloud(tmp_path / "h.ply")
    (tmp_path / "f.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
                                     b"property float z\nend_header\n1 2 3\n4 five 6\n")
    with pytest.raises(io.CloudFormatError, match=r"f\.ply, line 9"):
        io.read_point_cloud(tmp_path / "f.ply")
    (tmp_path / "n.ply").write_bytes(b"plx\n")
    with pytest.raises(io.CloudFormatError, match="not a PLY file"):
        io.read_point_cloud(tmp_path / "n.ply")


@pytest.mark.parametrize("ext", [".ply", ".xyz", ".txt", ".npy", ".npz"])
def test_coordinates_keep_their_precision(tmp_path, ext):
    p, n = _cloud(200)
    utm = p.astype(np.float64) * 3.0 + [512345.123, 4123456.789, 250.5]  # float32 would move them by ~0.1
    tiny = (p * 1e-6).astype(np.float32)  # a fixed "%.6f" would write these as zeros
    for name, points in (("utm", utm), ("tiny", tiny)):
        io.write_point_cloud(tmp_path / (name + ext), points, n)
        q, m = io.read_point_cloud(tmp_path / (name + ext))
        assert q.dtype == points.dtype or ext in io.TEXT_EXTENSIONS  # text: the decimals as written, float64
        np.testing.assert_array_equal(q.astype(points.dtype), points)
        np.testing.assert_allclose(m, n, atol=1e-7)
    if ext == ".ply":
        assert b"property double x" in (tmp_path / "utm.ply").read_bytes()[:300]
        assert b"property float x" in (tmp_path / "tiny.ply").read_bytes()[:300]


def test_colour_columns_are_not_normals(tmp_path):
    p, n = _cloud(50)
    rgb = np.random.default_rng(1).integers(0, 256, (50, 3))
    np.savetxt(tmp_path / "rgb.txt", np.concatenate([p, rgb], 1))
    with pytest.warns(UserWarning, match="columns 4-6 are not unit vectors"):
        q, m = io.read_point_cloud(tmp_path / "rgb.txt")
    assert m is None
    np.savetxt(tmp_path / "normals.txt", np.concatenate([p, n], 1), fmt="%.6f")
    assert io.read_point_cloud(tmp_path / "normals.txt")[1] is not None
    nan = n.copy()
    nan[7] = np.nan
    np.savez(tmp_path / "nan.npz", points=p, normals=nan)
    with pytest.raises(io.CloudFormatError, match=r"nan\.npz: point 7 has NaN or Inf normal"):
        io.read_point_cloud(tmp_path / "nan.npz")
    assert io.read_point_cloud(tmp_path / "nan.npz", with_normals=False)[1] is None
    np.save(tmp_path / "nan.npy", np.concatenate([p, nan], 1))  # it said "lengths 1 to 1"
    with pytest.warns(UserWarning, match=r"not unit vectors \(lengths 1 to 1; 1 rows hold NaN/Inf\)"):
        assert io.read_point_cloud(tmp_path / "nan.npy")[1] is None


def test_leica_pts_and_hints_for_csv_and_headers(tmp_path):
    p, _ = _cloud(30)
    rows = np.concatenate([p, np.full((30, 1), -1200), np.full((30, 3), 128)], 1)  # x y z intensity r g b
    np.savetxt(tmp_path / "scan.pts", rows, header="30", comments="")
    with pytest.warns(UserWarning, match="not unit vectors"):
        q, m = io.read_point_cloud(tmp_path / "scan.pts")
    np.testing.assert_allclose(q, p, atol=1e-6)
    assert m is None
    np.savetxt(tmp_path / "c.txt", p, delimiter=",")
    with pytest.raises(io.CloudFormatError, match="not commas"):
        io.read_point_cloud(tmp_path / "c.txt")
    np.savetxt(tmp_path / "h.txt", p, header="x y z", comments="")
    with pytest.raises(io.CloudFormatError, match="line 1: .*a header line\\? start it with '#'"):
        io.read_point_cloud(tmp_path / "h.txt")
    # a bad row of a .pts was reported as line 2, "expected 1 numbers like the first row" (the count line)
    lines = (tmp_path / "scan.pts").read_text().splitlines()
    lines[20] = "1.0 2.0"
    (tmp_path / "bad.pts").write_text("\n".join(lines) + "\n")
    with pytest.raises(io.CloudFormatError, match="bad.pts, line 21: expected 7 numbers like the first row, found 2$"):
        io.read_point_cloud(tmp_path / "bad.pts")
    (tmp_path / "count.xyz").write_text("30\n" + "\n".join(lines[1:]) + "\n")
    with pytest.raises(io.CloudFormatError, match="line 2: .*looks like a point count: remove it \\(a .pts cloud may keep it\\)"):
        io.read_point_cloud(tmp_path / "count.xyz")


def test_text_from_windows_editors_and_other_encodings(tmp_path):
    """A UTF-8 byte-order mark (Notepad) and a Latin-1 comment are not data: they used to read as 'field 1 is
    not a number' and 'somewhere: inconsistent number of columns'."""
    bom = "\ufeff".encode()
    (tmp_path / "a.xyz").write_bytes(bom + b"1 2 3\r\n4 5 6\r\n")
    (tmp_path / "a.pidx").write_bytes(bom + b"1\n")
    (tmp_path / "b.pts").write_bytes(bom + b"2\n1 2 3\n4 5 6\n")
    (tmp_path / "c.xyz").write_bytes(b"# scann\xe9 au Li\xe8ge\n1 2 3\n")
    (tmp_path / "l.txt").write_bytes(bom + b"a\r\nb\r\n")
    for name in ("a.xyz", "b.pts"):
        np.testing.assert_array_equal(io.read_point_cloud(tmp_path / name)[0], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(io.read_point_cloud(tmp_path / "c.xyz")[0], [[1, 2, 3]])
    assert io.read_pcpnet_shape(tmp_path, "a").pidx.tolist() == [1]
    assert io.read_list(tmp_path / "l.txt") == ["a", "b"]


def test_corrupt_files_name_the_problem(tmp_path):
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\n" \
             b"property float y\nproperty float z\nend_header\n"
    (tmp_path / "huge.ply").write_bytes(header + bytes(120))
    with pytest.raises(io.CloudFormatError, match="announces 1000000000000 records"):
        io.read_point_cloud(tmp_path / "huge.ply")
    (tmp_path / "two.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                       b"property float x\nend_header\n1 2\n")
    with pytest.raises(io.CloudFormatError, match="two properties named 'x'"):
        io.read_point_cloud(tmp_path / "two.ply")
    (tmp_path / "prop.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty\nend_header\n1\n")
    with pytest.raises(io.CloudFormatError, match="bad property line 'property'$"):
        io.read_point_cloud(tmp_path / "prop.ply")
    lists = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n" \
            b"property float z\nproperty list uchar float extra\nend_header\n"
    (tmp_path / "list.ply").write_bytes(lists + np.zeros(3, "<f4").tobytes() + bytes([5]))
    with pytest.raises(io.CloudFormatError, match="ends in record 0 of element 'vertex'"):
        io.read_point_cloud(tmp_path / "list.ply")
    # a text table named .npy used to be called "pickled data" (numpy's word for any non-.npy file)
    for name, data, said in (("empty.npy", b"", r"not a \.npy file"), ("text.npz", b"1 2 3\n", r"not a \.npz file"),
                             ("text.npy", b"1 2 3\n", r"not a \.npy file \(numpy\.save writes those\); name a text"),
                             ("cut.npz", b"PK\x03\x04abc", "not a readable")):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(io.CloudFormatError, match=said):
            io.read_point_cloud(tmp_path / name)
    np.save(tmp_path / "text.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(io.CloudFormatError, match="numeric array"):
        io.read_point_cloud(tmp_path / "text.npy")
    np.savez(tmp_path / "no_points.npz", xyz=np.zeros((2, 3)))
    with pytest.raises(io.CloudFormatError, match="needs an array named 'points'"):
        io.read_point_cloud(tmp_path / "no_points.npz")
    with pytest.raises(FileNotFoundError, match="is a folder"):
        io.read_point_cloud(tmp_path)


def test_outputs_get_ordinary_permissions(tmp_path):
    p, _ = _cloud(20)
    umask = os.umask(0o022)
    try:
        io.write_point_cloud(tmp_path / "a.ply", p)
    finally:
        os.umask(umask)
    assert os.stat(tmp_path / "a.ply").st_mode & 0o777 == 0o644
    os.chmod(tmp_path / "a.ply", 0o640)
    io.write_point_cloud(tmp_path / "a.ply", p, overwrite=True)
    assert os.stat(tmp_path / "a.ply").st_mode & 0o777 == 0o640


def test_check_output_guards_every_file_a_writer_makes(tmp_path):
    (tmp_path / "a.ply").write_bytes(b"")
    (tmp_path / "a.normals").write_bytes(b"")
    inputs = [str(tmp_path / "a.ply"), str(tmp_path / "a.normals")]
    with pytest.raises(FileExistsError, match=r"a\.normals is an input"):  # a.xyz would write a.normals
        io.check_output(str(tmp_path / "a.xyz"), inputs, overwrite=True)
    with pytest.raises(FileExistsError, match=r"a\.ply is an input"):
        io.check_output(str(tmp_path / "a.ply"), inputs[:1], overwrite=False, may_replace_inputs=True)
    io.check_output(str(tmp_path / "a.ply"), inputs[:1], overwrite=True, may_replace_inputs=True)
    os.link(tmp_path / "a.ply", tmp_path / "hard.ply")  # it said "already exists", or let it through with --overwrite
    with pytest.raises(FileExistsError, match=r"hard\.ply is an input"):
        io.check_output(str(tmp_path / "hard.ply"), inputs[:1], overwrite=True)
    with pytest.raises(ValueError, match="unsupported output extension"):
        io.check_output(str(tmp_path / "a.png"), inputs, overwrite=False)
    (tmp_path / "d.ply").mkdir()
    with pytest.raises(IsADirectoryError, match="is a folder"):
        io.check_output(str(tmp_path / "d.ply"), inputs, overwrite=True)
    # found before the work, not by the writer after it (they failed with a raw errno on a temp file)
    with pytest.raises(NotADirectoryError, match=r"a\.ply is a file, not a folder"):
        io.check_output(str(tmp_path / "a.ply" / "new" / "b.ply"), inputs, overwrite=True)
    io.check_output(str(tmp_path / "new" / "deeper" / "b.ply"), inputs, overwrite=False)  # writers make folders
    if os.path.isdir("/proc/self"):  # a folder that takes no new files, whoever asks (root too)
        with pytest.raises(PermissionError, match="/proc: cannot write b.ply there"):
            io.check_output("/proc/b.ply", inputs, overwrite=False)


def test_a_stale_cache_is_not_served(tmp_path):
    np.savetxt(tmp_path / "s.normals", [[0, 0, 1]] * 3)
    np.savetxt(tmp_path / "old.normals", [[1, 0, 0]] * 3)
    os.utime(tmp_path / "old.normals", (1e9, 1e9))  # an older file, copied over with its time (cp -p)
    assert io._cached_text_array(str(tmp_path / "s.normals"), 3, True)[0, 2] == 1  # builds the cache
    os.replace(tmp_path / "old.normals", tmp_path / "s.normals")
    assert io._cached_text_array(str(tmp_path / "s.normals"), 3, True)[0, 0] == 1


# -------------------------------------------------------------------------- the genuine PCPNet files
def test_genuine_pcpnet_files(shared_dir, tmp_path):
    folder = os.path.join(shared_dir, "data", "pcpnet")
    shape = io.read_pcpnet_shape(folder, "armadillo100k")  # a read-only folder: no cache, no error
    assert shape.points.shape == (100000, 3) and shape.normals.shape == (100000, 3)
    assert shape.curv.shape == (100000, 2) and shape.pidx.shape == (5000,)
    assert np.unique(shape.pidx).size == 5000 and shape.pidx.max() < 100000
    np.testing.assert_allclose(np.linalg.norm(shape.normals, axis=1), 1, atol=1e-5)
    lists = pcpnet.available_lists(folder)
    all_test = io.read_list(lists["testset_all"])
    assert len(all_test) == 108 and not any("\r" in n for n in all_test)
    assert len(io.read_list(lists["trainingset_whitenoise"])) == 32
    assert all(len(io.read_list(lists[n])) == 19 for n in
               ("testset_no_noise", "testset_low_noise", "testset_med_noise", "testset_high_noise"))
    bunny = io.read_pcpnet_shape(folder, "bunny100k")
    assert bunny.pidx is None and bunny.normals is not None
    points, normals = io.read_point_cloud(os.path.join(folder, "bunny100k.xyz"))
    assert points.dtype == np.float64  # as read: six decimals are more than float32 holds
    np.testing.assert_array_equal(points, bunny.points)
    # the sibling .normals is picked up
    np.testing.assert_array_equal(normals, bunny.normals)


# ------------------------------------------------------------------------------------- download
class _RangeHandler(http.server.BaseHTTPRequestHandler):
    payload = b""
    ranges = []

    def do_GET(self):
        start = 0
        rng = self.headers.get("Range")
        type(self).ranges.append(rng)
        if rng:
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(self.payload):
                self.send_response(416)
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(self.payload) - 1}/{len(self.payload)}")
        else:
            self.send_response(200)
        body = self.payload[start:]
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture
def zip_server(tmp_path):
    src = tmp_path / "pclouds.zip"
    with zipfile.ZipFile(src, "w") as z:
        z.writestr("pclouds/a100k.xyz", "0 0 0\n1 1 1\n1 0 0\n")
        z.writestr("pclouds/a100k.normals", "0 0 1\n0 0 1\n0 0 1\n")
        z.writestr("pclouds/testset_x.txt", "a100k\r\n")
    _RangeHandler.payload, _RangeHandler.ranges = src.read_bytes(), []
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _RangeHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/pclouds.zip", _RangeHandler
    server.shutdown()
    server.server_close()


def test_download_unpack_and_resume(tmp_path, zip_server):
    url, handler = zip_server
    out = tmp_path / "data"
    names = pcpnet.download_pcpnet(str(out), url=url, show_progress=False)
    assert sorted(names) == ["a100k.normals", "a100k.xyz", "testset_x.txt"]
    assert (out / "list" / "testset_x.txt").is_file() and (out / "a100k.xyz").is_file()
    assert io.read_pcpnet_shape(str(out), "a100k").normals.shape == (3, 3)
    # resume: half of the file is already there as .part
    again = tmp_path / "again"
    again.mkdir()
    (again / "pclouds.zip.part").write_bytes(handler.payload[:40])
    pcpnet.download_pcpnet(str(again), url=url, show_progress=False)
    assert handler.ranges[-1] == "bytes=40-"
    assert (again / "pclouds.zip").read_bytes() == handler.payload


def test_download_integrity_and_offline(tmp_path, zip_server):
    url, handler = zip_server
    with pytest.raises(pcpnet.DownloadError, match="sha256"):
        pcpnet.download_pcpnet(str(tmp_path / "d"), url=url, sha256="0" * 64, show_progress=False)
    bad = tmp_path / "bad.zip"
    bad.write_bytes(handler.payload[:-60])
    with pytest.raises(pcpnet.DownloadError, match="not a valid zip"):
        pcpnet.download_pcpnet(str(tmp_path / "e"), zip_path=str(bad))
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(pcpnet.DownloadError, match="geometry.cs.ucl.ac.uk"):
        pcpnet.download_pcpnet(str(tmp_path / "f"), url=f"http://127.0.0.1:{port}/pclouds.zip", timeout=2,
                               show_progress=False)
    with pytest.raises(FileNotFoundError, match="no such file"):
        pcpnet.download_pcpnet(str(tmp_path / "g"), zip_path=str(tmp_path / "none.zip"))
    assert not (tmp_path / "f").exists() and not (tmp_path / "g").exists()  # failures leave no empty folder

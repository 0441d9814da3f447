"""Point-cloud I/O: the PCPNet file layout (.xyz, .normals, .curv, .pidx, list files) with a float32
.npy cache, and general clouds (PLY ascii/binary with or without normals, .xyz/.txt/.pts, .npy/.npz).

Every reader raises `CloudFormatError` naming the file and the line or field that is wrong. Every
writer writes atomically (a temporary file renamed into place) and refuses to replace an existing
file unless `overwrite=True`, so an interrupted run never leaves a half-written file and an input is
never clobbered by accident.
"""
import os
import tempfile
import warnings
import zipfile

import numpy as np

TEXT_EXTENSIONS = (".xyz", ".txt", ".pts")
CLOUD_EXTENSIONS = TEXT_EXTENSIONS + (".ply", ".npy", ".npz")


class CloudFormatError(ValueError):
    """A point-cloud or mesh file that cannot be read; the message names the file and the place."""


# ----------------------------------------------------------------------------------------- writing
def atomic_write(path, write_fn, overwrite=False, mode="wb"):
    """Call write_fn(file) on a temporary file next to `path`, then rename it into place."""
    path = os.fspath(path)
    if not overwrite:
        _refuse_existing(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        os.chmod(tmp, _file_mode(path))  # mkstemp makes 0600 files: give the output what open() would
        with os.fdopen(fd, mode) as f:
            write_fn(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _refuse_existing(path):
    if os.path.exists(path):
        # reached from the CLI too (a file made after its up-front check, a duplicate in its arguments)
        raise FileExistsError(f"{path} already exists; refusing to overwrite it (pass --overwrite, or "
                              "overwrite=True in Python, or choose another output path)")


def write_text(path, text, overwrite=False):
    """ASCII `text` written atomically (see `atomic_write`)."""
    atomic_write(path, lambda f: f.write(text.encode("ascii")), overwrite=overwrite)


def _file_mode(path):
    """The permissions of the file being replaced, or those of a new file under the current umask."""
    if os.path.exists(path):
        return os.stat(path).st_mode & 0o7777
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def format_rows(array, fmt):
    """Text of a 2-D array, one row per line, every value with `fmt` (e.g. "%.6f"; or one per column). Plain `%`
    formatting is deterministic across platforms, which keeps generated files bit-identical."""
    array = np.asarray(array)
    if array.ndim == 1:
        array = array[:, None]
    if array.shape[0] == 0:
        return ""
    line = " ".join([fmt] * array.shape[1] if isinstance(fmt, str) else fmt) + "\n"
    return (line * array.shape[0]) % tuple(array.ravel().tolist())


def write_text_array(path, array, fmt="%.6f", overwrite=False, newline="\n"):
    text = format_rows(array, fmt)
    if newline != "\n":
        text = text.replace("\n", newline)
    write_text(path, text, overwrite=overwrite)


# ----------------------------------------------------------------------------------------- reading
def _open_text(path):
    """A text file to read numbers or names from: a UTF-8 byte-order mark (Windows editors write one) is
    skipped and bytes that are not UTF-8 (a Latin-1 comment) are replaced, so only the data can fail."""
    return open(path, "r", encoding="utf-8-sig", errors="replace")


def _first_bad_line(path, ncols, skiprows=0):
    """Locate the first line after `skiprows` that is not `ncols` numbers (slow path, only after a
    failed parse)."""
    first = first_line = None
    with _open_text(path) as f:
        for lineno, line in enumerate(f, 1):
            fields = line.split()
            if lineno <= skiprows or not fields or fields[0].startswith("#"):
                continue
            first, first_line = first or len(fields), first_line or fields
            if ncols is not None and len(fields) < ncols:
                return lineno, f"expected {ncols} numbers, found {len(fields)}: {line.strip()[:60]!r}"
            if ncols is None and len(fields) != first:
                count = first == 1 and first_line[0].isdigit()
                hint = "; the first row looks like a point count: remove it (a .pts cloud may keep it)" if count else ""
                return lineno, f"expected {first} numbers like the first row, found {len(fields)}{hint}"
            for pos, field in enumerate(fields[:ncols] if ncols else fields, 1):
                try:
                    float(field)
                except ValueError:
                    hint = ("; separate values by spaces or tabs, not commas" if "," in field else
                            "; a header line? start it with '#'" if lineno == 1 else "")
                    return lineno, f"field {pos} is not a number: {field!r}{hint}"
    return None, "inconsistent number of columns"


def _pts_count_line(path):
    """1 when the first line of a Leica .pts file is its point count (a lone integer), else 0."""
    with _open_text(path) as f:
        first = f.readline().split()
    return int(len(first) == 1 and first[0].isdigit())


def _require_file(path, what="a file"):
    """Before a reader opens `path`: a missing path, or a folder, said as such."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} is a folder; give {what}" if os.path.isdir(path) else f"{path}: no such file")


def read_text_array(path, ncols=None, dtype=np.float64, skiprows=0):
    """Whitespace-separated numbers, one row per line ('#' comments and blank lines ignored), after
    `skiprows` lines. With `ncols`, the first `ncols` columns of every row are returned and fewer is
    an error."""
    path = os.fspath(path)
    _require_file(path)
    try:
        with warnings.catch_warnings():  # an empty file: numpy warns, then our error says it better
            warnings.simplefilter("ignore", UserWarning)
            with _open_text(path) as f:
                data = np.loadtxt(f, dtype=np.float64, comments="#", ndmin=2, skiprows=skiprows)
    except ValueError:
        lineno, why = _first_bad_line(path, ncols, skiprows)
        where = f"line {lineno}" if lineno else "somewhere"
        raise CloudFormatError(f"{path}, {where}: {why}") from None
    if data.size == 0:
        raise CloudFormatError(f"{path}: the file holds no data rows")
    if ncols is not None:
        if data.shape[1] < ncols:
            lineno, why = _first_bad_line(path, ncols, skiprows)
            raise CloudFormatError(f"{path}, line {lineno or 1}: {why}")
        data = data[:, :ncols]
    if not np.isfinite(data).all():
        row = int(np.nonzero(~np.isfinite(data).all(1))[0][0])
        raise CloudFormatError(f"{path}: data row {row + 1} holds NaN or Inf; repair or remove it")
    return data.astype(dtype, copy=False)


def read_index_file(path, num_points=None):
    """A .pidx: 0-based integer indices, one per line; checked to be in range and distinct."""
    path = os.fspath(path)
    values = read_text_array(path, ncols=1)[:, 0]
    idx = values.astype(np.int64)
    if not np.array_equal(idx, values):
        row = int(np.nonzero(idx != values)[0][0])
        raise CloudFormatError(f"{path}, data row {row + 1}: {values[row]!r} is not an integer index")
    if idx.min() < 0 or (num_points is not None and idx.max() >= num_points):
        raise CloudFormatError(f"{path}: indices span [{idx.min()}, {idx.max()}] but the cloud has "
                               f"{num_points} points (0-based indices expected)")
    if np.unique(idx).size != idx.size:
        raise CloudFormatError(f"{path}: holds repeated indices; evaluation indices must be distinct")
    return idx


def read_list(path):
    """A PCPNet list file: one cloud name per line; CRLF endings and blank lines are tolerated."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such list file")
    with _open_text(path) as f:
        names = [line.strip() for line in f.read().splitlines()]
    names = [n for n in names if n]
    if not names:
        raise CloudFormatError(f"{path}: the list names no clouds")
    return names


def write_list(path, names, overwrite=False):
    """Write a list file with CRLF endings, as the official PCPNet lists have; UTF-8, as clouds may be named
    after files like Bäume.off (`read_list` reads it back)."""
    text = "".join(f"{n}\r\n" for n in names)
    atomic_write(path, lambda f: f.write(text.encode("utf-8")), overwrite=overwrite)


# ------------------------------------------------------------------------------------ PCPNet layout
PCPNET_FIELDS = {"points": (".xyz", 3), "normals": (".normals", 3), "curv": (".curv", 2)}


def _cache_path(path):
    return path + ".npy"


def _cached_text_array(path, ncols, use_cache, coordinates=False):
    """PCPNet's convention: a text file `F` is cached as float32 `F.npy` next to it; `coordinates` as
    float64, returned as `coordinate_dtype` makes them (a float32 cache of coordinates, as older
    versions wrote, is not served: it may have rounded them). The cache takes its text file's
    modification time and counts only while the two agree (an older file copied over the text with
    `cp -p` or `rsync -a` must not be served from the cache); a read-only folder just means no cache."""
    dtype = np.float64 if coordinates else np.float32
    data = None
    cache = _cache_path(path)
    source = os.stat(path)
    if use_cache and os.path.isfile(cache) and os.stat(cache).st_mtime_ns == source.st_mtime_ns:
        try:
            data = np.load(cache, allow_pickle=False)
            if not (data.ndim == 2 and data.shape[1] == ncols and data.dtype == dtype):
                data = None
        except (OSError, ValueError):
            data = None
    if data is None:
        data = read_text_array(path, ncols=ncols, dtype=dtype)
        if use_cache:
            try:
                atomic_write(cache, lambda f: np.save(f, data), overwrite=True)
                os.utime(cache, ns=(source.st_atime_ns, source.st_mtime_ns))
            except OSError:
                pass
    return coordinate_dtype(data) if coordinates else data


class PCPNetShape:
    """One cloud in the PCPNet layout: points (n, 3) float32 (float64 where float32 would round
    them) and, where the files exist, normals (n, 3), curvatures (n, 2) and evaluation indices
    pidx (int64)."""

    def __init__(self, name, points, normals=None, curv=None, pidx=None):
        self.name, self.points, self.normals, self.curv, self.pidx = name, points, normals, curv, pidx

    def __repr__(self):
        have = [f for f in ("normals", "curv", "pidx") if getattr(self, f) is not None]
        return f"PCPNetShape({self.name!r}, {len(self.points)} points, with {', '.join(have) or 'nothing else'})"


def pcpnet_file(folder, name, field):
    ext = ".pidx" if field == "pidx" else PCPNET_FIELDS[field][0]
    return os.path.join(folder, name + ext)


def read_pcpnet_shape(folder, name, use_cache=True, fields=("normals", "curv", "pidx")):
    """Read `name`.xyz and whichever of .normals/.curv/.pidx exist (among `fields`) from `folder`."""
    xyz = pcpnet_file(folder, name, "points")
    if not os.path.isfile(xyz):
        raise FileNotFoundError(f"{xyz}: no such file (cloud {name!r} in {folder})")
    points = _cached_text_array(xyz, 3, use_cache, coordinates=True)
    extra = {}
    for field in fields:
        path = pcpnet_file(folder, name, field)
        if not os.path.isfile(path):
            extra[field] = None
        elif field == "pidx":
            extra[field] = read_index_file(path, num_points=len(points))
        else:
            extra[field] = _cached_text_array(path, PCPNET_FIELDS[field][1], use_cache)
            if len(extra[field]) != len(points):
                raise CloudFormatError(f"{path}: has {len(extra[field])} rows but {xyz} has {len(points)} points")
    return PCPNetShape(name, points, **extra)


def write_pcpnet_shape(folder, name, points, normals=None, curv=None, pidx=None, overwrite=False):
    """Write the PCPNet files of one cloud (%.6f text as in the release); returns the paths written.
    The cloud is written as a whole: without `overwrite` any existing file of it is refused before
    any is written; with it, the files of the old cloud that this one lacks are removed (an old .pidx
    must not pass for this cloud's). The .xyz, which makes the cloud exist for `read_pcpnet_shape`,
    goes first and comes back last, so an interrupted write leaves the old cloud, none, or the new."""
    values = {"points": points, "normals": normals, "curv": curv, "pidx": pidx}
    _check_shape_arrays(name, values)
    paths = {field: pcpnet_file(folder, name, field) for field in values}
    if not overwrite:
        for path in paths.values():
            _refuse_existing(path)
    texts = {field: format_rows(value, "%d" if field == "pidx" else "%.6f")
             for field, value in values.items() if value is not None}
    for path in paths.values():
        if os.path.exists(path):
            os.remove(path)
    for field in ("normals", "curv", "pidx", "points"):
        if field in texts:
            write_text(paths[field], texts[field], overwrite=True)
    return [paths[field] for field in ("points", "normals", "curv", "pidx") if field in texts]


def _check_shape_arrays(name, values):
    """Refuse, before any file is written, what `read_pcpnet_shape` would refuse on reading back."""
    points = np.asarray(values["points"])
    for field, (_, ncols) in PCPNET_FIELDS.items():
        value = values[field]
        if value is None:
            continue
        array = np.asarray(value)
        if array.ndim != 2 or array.shape[1] != ncols or len(array) == 0:
            raise ValueError(f"cloud {name!r}: {field} must be a non-empty (n, {ncols}) array, got shape {array.shape}")
        if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array) or not np.isfinite(array).all():
            raise ValueError(f"cloud {name!r}: {field} must be finite real numbers (no NaN/Inf)")
        if len(array) != len(points):
            raise ValueError(f"cloud {name!r}: {field} has {len(array)} rows but points has {len(points)}")
    if values["pidx"] is not None:
        pidx = np.asarray(values["pidx"])
        # whole numbers of any real dtype, as read_index_file reads them back
        if (pidx.ndim != 1 or len(pidx) == 0 or pidx.dtype.kind not in "iuf"
                or not np.array_equal(np.trunc(pidx), pidx)):
            raise ValueError(f"cloud {name!r}: pidx must be a non-empty 1-D array of integer indices, got "
                             f"{pidx.dtype} {pidx.shape}")
        if pidx.min() < 0 or pidx.max() >= len(points) or np.unique(pidx).size != pidx.size:
            raise ValueError(f"cloud {name!r}: pidx must be distinct 0-based indices below {len(points)}")


# --------------------------------------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply_header(f, path):
    first = f.readline()
    if first.strip() != b"ply":
        raise CloudFormatError(f"{path}, line 1: not a PLY file (expected 'ply', found {first[:20]!r})")
    fmt, elements, lineno = None, [], 1
    while True:
        raw = f.readline()
        lineno += 1
        if not raw:
            raise CloudFormatError(f"{path}: the PLY header has no 'end_header' line")
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            if len(words) < 2 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise CloudFormatError(f"{path}, header line {lineno}: unknown PLY format {' '.join(words[1:])!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise CloudFormatError(f"{path}, header line {lineno}: bad element line {' '.join(words)!r}")
            elements.append({"name": words[1], "count": int(words[2]), "props": []})
        elif words[0] == "property":
            if not elements:
                raise CloudFormatError(f"{path}, header line {lineno}: property before any element")
            if words[-1] in (prop[0] for prop in elements[-1]["props"]):
                raise CloudFormatError(f"{path}, header line {lineno}: element {elements[-1]['name']!r} has two "
                                       f"properties named {words[-1]!r}")
            if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
                elements[-1]["props"].append((words[4], "list", words[2], words[3]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1]["props"].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise CloudFormatError(f"{path}, header line {lineno}: bad property line {' '.join(words)!r}")
        else:
            raise CloudFormatError(f"{path}, header line {lineno}: unexpected {words[0]!r}")
    if fmt is None:
        raise CloudFormatError(f"{path}: the PLY header has no 'format' line")
    return fmt, elements


def _read_exact(f, nbytes, end, path, el, record=None):
    """`nbytes` from `f` (whose size is `end`), or an error naming the element: a count in the header
    larger than the file is caught before the read (a corrupt count of 10**12 records must not try
    to allocate them)."""
    if nbytes > end - f.tell():
        where = f"in record {record} of" if record is not None else "inside"
        raise CloudFormatError(f"{path}: the file ends {where} element {el['name']!r} (the header announces "
                               f"{el['count']} records); the file is truncated or its header is wrong")
    return f.read(nbytes)


def _read_ply_binary_element(f, el, endian, path):
    props = el["props"]
    end = os.fstat(f.fileno()).st_size
    if all(p[1] != "list" for p in props):
        dtype = np.dtype([(p[0], endian + p[1]) for p in props])
        return np.frombuffer(_read_exact(f, dtype.itemsize * el["count"], end, path, el), dtype=dtype)
    if len(props) == 1:
        # The usual face element (one list of indices): try the all-triangles layout in one read.
        name, _, count_t, item_t = props[0]
        ct, it = np.dtype(endian + _PLY_TYPES[count_t]), np.dtype(endian + _PLY_TYPES[item_t])
        start = f.tell()
        tri = np.dtype([("n", ct), ("v", it, (3,))])
        buf = f.read(tri.itemsize * el["count"])
        if len(buf) == tri.itemsize * el["count"]:
            rec = np.frombuffer(buf, dtype=tri)
            if (rec["n"] == 3).all():
                return {name: rec["v"].astype(np.int64)}
        f.seek(start)
    out = {p[0]: [] for p in props}
    for i in range(el["count"]):
        for p in props:
            if p[1] == "list":
                ct, it = np.dtype(endian + _PLY_TYPES[p[2]]), np.dtype(endian + _PLY_TYPES[p[3]])
                n = int(np.frombuffer(_read_exact(f, ct.itemsize, end, path, el, i), ct)[0])
                items = np.frombuffer(_read_exact(f, it.itemsize * n, end, path, el, i), it)
                out[p[0]].append(items.astype(np.int64 if it.kind in "iu" else np.float64))  # indices, or texcoords
            else:
                t = np.dtype(endian + p[1])
                out[p[0]].append(np.frombuffer(_read_exact(f, t.itemsize, end, path, el, i), t)[0])
    return out


def _read_ply_ascii_element(lines, start, el, path, header_lines):
    props, count = el["props"], el["count"]
    if start + count > len(lines):
        raise CloudFormatError(f"{path}: element {el['name']!r} needs {count} lines but the file ends "
                               f"after {len(lines) - start}")
    rows = lines[start:start + count]
    if all(p[1] != "list" for p in props):
        try:
            values = np.array(" ".join(rows).split(), dtype=np.float64)
        except ValueError:
            values = None
        if values is None or values.size != count * len(props):
            for i, row in enumerate(rows):
                fields = row.split()
                bad = len(fields) != len(props)
                if not bad:
                    try:
                        [float(x) for x in fields]
                    except ValueError:
                        bad = True
                if bad:
                    raise CloudFormatError(f"{path}, line {header_lines + start + i + 1}: expected "
                                           f"{len(props)} numbers for element {el['name']!r}, got {row.strip()[:60]!r}")
        values = values.reshape(count, len(props))
        return {p[0]: values[:, j] for j, p in enumerate(props)}
    out = {p[0]: [] for p in props}
    for i, row in enumerate(rows):
        fields, pos = row.split(), 0
        try:
            for p in props:
                if p[1] == "list":
                    n = int(fields[pos])
                    kind = np.int64 if _PLY_TYPES[p[3]][0] in "iu" else np.float64  # indices, or texcoords
                    out[p[0]].append(np.array(fields[pos + 1:pos + 1 + n], dtype=kind))
                    pos += 1 + n
                else:
                    out[p[0]].append(float(fields[pos]))
                    pos += 1
        except (ValueError, IndexError):
            raise CloudFormatError(f"{path}, line {header_lines + start + i + 1}: malformed "
                                   f"{el['name']!r} record {row.strip()[:60]!r}") from None
    return out


def read_ply(path):
    """Parse a PLY file into {element name: {property name: array or list of arrays}}."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        fmt, elements = _read_ply_header(f, path)
        data = {}
        if fmt == "ascii":
            header_end = f.tell()
            f.seek(0)
            header_lines = f.read(header_end).count(b"\n")
            body = f.read().decode("ascii", errors="replace")
            lines = [ln for ln in body.splitlines() if ln.strip() and not ln.startswith("comment")]
            start = 0
            for el in elements:
                data[el["name"]] = _read_ply_ascii_element(lines, start, el, path, header_lines)
                start += el["count"]
        else:
            endian = "<" if fmt == "binary_little_endian" else ">"
            for el in elements:
                data[el["name"]] = _read_ply_binary_element(f, el, endian, path)
    return data


# nx ny nz (what write_ply writes; Open3D, MeshLab, CloudCompare), normal_x ... (PCL)
_PLY_NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))


def _ply_vertex_arrays(path, data):
    if "vertex" not in data:
        raise CloudFormatError(f"{path}: the PLY file has no 'vertex' element")
    v = data["vertex"]
    names = v.dtype.names if isinstance(v, np.ndarray) else tuple(v)
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise CloudFormatError(f"{path}: the vertex element lacks propert{'ies' if len(missing) > 1 else 'y'} "
                               f"{', '.join(missing)} (has {', '.join(names)})")
    points = np.stack([np.asarray(v[c], dtype=np.float64) for c in "xyz"], 1)
    normals = None
    for columns in _PLY_NORMAL_NAMES:
        if all(c in names for c in columns):
            normals = np.stack([np.asarray(v[c], dtype=np.float64) for c in columns], 1)
            break
    return points, normals


def write_ply(path, points, normals=None, binary=True, overwrite=False):
    """PLY with x y z [nx ny nz]; binary little endian unless `binary=False`. Coordinates are float
    unless float32 would round them (`coordinate_dtype`): then double."""
    points = coordinate_dtype(points)
    normals = None if normals is None else np.asarray(normals, dtype=np.float32)
    _check_cloud(path, points, normals)  # what read_point_cloud would refuse is not written
    _write_checked_ply(path, points, normals, binary, overwrite)


def _write_checked_ply(path, points, normals, binary, overwrite):
    """`write_ply` for points and normals that `coordinate_dtype` and `_check_cloud` have passed."""
    props = [(c, points.dtype) for c in "xyz"]
    if normals is not None:
        props += [(c, np.dtype(np.float32)) for c in ("nx", "ny", "nz")]
    table = np.empty(len(points), dtype=[(c, t.newbyteorder("<")) for c, t in props])
    for i, c in enumerate("xyz"):
        table[c] = points[:, i]
        if normals is not None:
            table["n" + c] = normals[:, i]
    header = ("ply\nformat {} 1.0\ncomment written by msecnet\nelement vertex {}\n".format(
        "binary_little_endian" if binary else "ascii", len(table))
        + "".join(f"property {'double' if t == np.float64 else 'float'} {c}\n" for c, t in props) + "end_header\n")

    def write(f):
        f.write(header.encode("ascii"))
        if binary:
            f.write(table.tobytes())
        else:
            f.write(_table_text(points, normals).encode("ascii"))

    atomic_write(path, write, overwrite=overwrite)


# ------------------------------------------------------------------------------- any point cloud
def coordinate_dtype(points):
    """`points` as float32 where that keeps every value, float64 where float32 would round them
    (georeferenced scans: float32 has ~7 digits, a UTM northing ~10)."""
    points = np.asarray(points)
    if points.dtype == np.float32:
        return points
    as_double = points.astype(np.float64)
    as_float = as_double.astype(np.float32)
    return as_float if np.array_equal(as_float, as_double) else as_double


def _table_text(points, normals):
    """Rows of points [and normals] that read back to the same values: 9 significant digits keep a
    float32, the shortest repr a float64 (a fixed %.6f would turn a millimetre-sized cloud to zeros)."""
    point_fmt = "%.9g" if points.dtype == np.float32 else "%r"
    if normals is None:
        return format_rows(points, point_fmt)
    return format_rows(np.concatenate([points.astype(np.float64), normals], 1), [point_fmt] * 3 + ["%.9g"] * 3)


def _check_cloud(path, points, normals):
    if points.ndim != 2 or points.shape[1] != 3:
        raise CloudFormatError(f"{path}: points must have shape (n, 3), got {points.shape}")
    if len(points) == 0:
        raise CloudFormatError(f"{path}: the cloud holds no points")
    for what, values in (("coordinates", points), ("normal", normals)):
        if values is not None and not np.isfinite(values).all():
            row = int(np.nonzero(~np.isfinite(values).all(1))[0][0])
            raise CloudFormatError(f"{path}: point {row} has NaN or Inf {what}; repair or remove it")
    if normals is not None and normals.shape != points.shape:
        raise CloudFormatError(f"{path}: normals have shape {normals.shape} but points {points.shape}")


def _not_unit(vectors):
    """None when every row is a unit vector (within 0.1), else what their lengths are."""
    lengths = np.linalg.norm(vectors, axis=1)
    if np.isfinite(lengths).all() and np.abs(lengths - 1).max() <= 0.1:
        return None
    bad = int((~np.isfinite(lengths)).sum())
    finite = lengths[np.isfinite(lengths)]
    spread = f"lengths {finite.min():.3g} to {finite.max():.3g}" if len(finite) else "no finite lengths"
    return spread + (f"; {bad} rows hold NaN/Inf" if bad else "")


def _normal_columns(path, table):
    """Columns 4-6 of a text or .npy table when they are unit vectors, else None: x y z r g b
    (CloudCompare) and x y z i r g b (Leica .pts) are as common as x y z nx ny nz."""
    if table.shape[1] < 6:
        return None
    why = _not_unit(table[:, 3:6])
    if why is None:
        return table[:, 3:6]
    warnings.warn(f"{path}: columns 4-6 are not unit vectors ({why}), so they are not read as normals", stacklevel=3)
    return None


_NUMPY_MAGIC = {".npy": b"\x93NUMPY", ".npz": b"PK"}


def load_numpy(path, ext):
    """The table of a .npy file, or the (points, normals) arrays of a .npz (None where absent), or a
    CloudFormatError."""
    try:
        with open(path, "rb") as f:  # numpy takes any other file for pickled data, and says that
            if not f.read(6).startswith(_NUMPY_MAGIC[ext]):
                raise CloudFormatError(f"{path}: not a {ext} file (numpy.save{'z' if ext == '.npz' else ''} writes "
                                       "those); name a text table .xyz or .txt")
        if ext == ".npy":
            return np.load(path, allow_pickle=False)
        with np.load(path, allow_pickle=False) as z:
            return tuple(z[name] if name in z else None for name in ("points", "normals"))
    except CloudFormatError:
        raise
    except (EOFError, ValueError, OSError, zipfile.BadZipFile) as e:
        raise CloudFormatError(f"{path}: not a readable {ext} array file ({e}); save the cloud with numpy.save "
                               "/ numpy.savez as a numeric array") from None


def read_point_cloud(path, with_normals=True):
    """Read a cloud from .xyz/.txt/.pts (3 columns; columns 4-6 are normals when they are unit
    vectors), .ply, .npy ((n,3) or (n,6)) or .npz (arrays 'points' and optionally 'normals'). A
    .xyz cloud's PCPNet-style sibling `.normals` file is read as its normals (not cached, unlike
    PCPNet-layout data: no files appear beside a user's cloud). Returns (points (n, 3) as precise
    as the file: float32, or float64 where float32 would round them; normals float32 (n, 3) or
    None, always None without `with_normals`)."""
    path = os.fspath(path)
    _require_file(path, "a point-cloud file")
    ext = os.path.splitext(path)[1].lower()
    if ext in TEXT_EXTENSIONS:
        table = read_text_array(path, skiprows=_pts_count_line(path) if ext == ".pts" else 0)
        if table.shape[1] < 3:
            raise CloudFormatError(f"{path}: rows need at least 3 numbers (x y z), found {table.shape[1]}")
        points, normals = table[:, :3], (_normal_columns(path, table) if with_normals else None)
    elif ext == ".ply":
        points, normals = _ply_vertex_arrays(path, read_ply(path))
    elif ext == ".npy":
        table = load_numpy(path, ext)
        if table.ndim != 2 or table.shape[1] not in (3, 6) or table.dtype.kind not in "fiu":
            raise CloudFormatError(f"{path}: a .npy cloud must be a numeric array of shape (n, 3) or (n, 6), "
                                   f"got {table.dtype} {table.shape}")
        points, normals = table[:, :3], (_normal_columns(path, table) if with_normals else None)
    elif ext == ".npz":
        points, normals = load_numpy(path, ext)
        if points is None:
            raise CloudFormatError(f"{path}: a .npz cloud needs an array named 'points'; save it with "
                                   "numpy.savez(path, points=..., normals=...)")
        if points.dtype.kind not in "fiu" or (normals is not None and normals.dtype.kind not in "fiu"):
            raise CloudFormatError(f"{path}: 'points' and 'normals' must be numeric arrays")
    else:
        raise CloudFormatError(f"{path}: unknown point-cloud extension {ext!r}; use one of {', '.join(CLOUD_EXTENSIONS)}")
    points = coordinate_dtype(points)
    if not with_normals:
        normals = None
    elif normals is None and ext == ".xyz":  # PCPNet's layout; the other formats hold their own normals
        sibling = os.path.splitext(path)[0] + ".normals"
        if os.path.isfile(sibling):
            normals = read_text_array(sibling, 3)
    normals = None if normals is None else np.asarray(normals, dtype=np.float32)
    _check_cloud(path, points, normals)
    return points, normals


def read_normals(path, num_points):
    """The normals that FILE gives for a cloud of `num_points` points:
    - a `.xyz`, `.pts` or `.ply` file is a cloud: its normals as `read_point_cloud` reads them
      (columns 4-6 when they are unit vectors, a `.xyz`'s sibling `.normals`, PLY nx ny nz);
    - a `.npz`: its array 'normals' (an array 'points' is optional);
    - any other file is a table (`.normals`, `.txt`, `.npy`, text of another name): 3 columns are
      the normals (a warning says so when they are not unit vectors: coordinates, perhaps), and of
      6 columns or more, columns 4-6 when they are unit vectors."""
    path = os.fspath(path)
    _require_file(path)
    ext = os.path.splitext(path)[1].lower()
    if ext in (".xyz", ".pts", ".ply"):
        normals = read_point_cloud(path)[1]
    elif ext == ".npz":
        normals = load_numpy(path, ext)[1]
    else:
        table = load_numpy(path, ext) if ext == ".npy" else read_text_array(path)
        if table.ndim != 2 or table.dtype.kind not in "fiu" or not (table.shape[1] == 3 or table.shape[1] >= 6):
            raise CloudFormatError(f"{path}: a table of normals has 3 columns (nx ny nz), or 6 or more with the "
                                   f"normals in columns 4-6 (x y z nx ny nz ...); got {table.dtype} {table.shape}")
        if table.shape[1] == 3:
            normals = table
            why = None if ext == ".normals" else _not_unit(table)  # PCPNet's own files may hold any lengths
            if why:
                warnings.warn(f"{path}: the normals are not unit vectors ({why}); if these are a cloud's "
                              "coordinates, give the file that holds its normals", stacklevel=2)
        else:
            normals = _normal_columns(path, table)
    if normals is None:
        raise CloudFormatError(f"{path} holds no normals" + (" (3 columns are coordinates in a .xyz; its normals go "
                                                            "in a sibling .normals file)" if ext == ".xyz" else ""))
    if normals.ndim != 2 or normals.shape[1] != 3 or normals.dtype.kind not in "fiu":
        raise CloudFormatError(f"{path}: normals must be a numeric (n, 3) array, got {normals.dtype} {normals.shape}")
    if len(normals) != num_points:
        raise ValueError(f"{path} has {len(normals)} normals but the cloud has {num_points} points")
    return normals.astype(np.float32, copy=False)


def output_paths(path):
    """Every file `write_point_cloud(path, ..., normals)` creates or replaces: .xyz puts normals in a
    sibling .normals (and removes an old one when written without)."""
    path = os.fspath(path)
    if os.path.splitext(path)[1].lower() == ".xyz":
        return [path, os.path.splitext(path)[0] + ".normals"]
    return [path]


def check_output(output, inputs, overwrite, may_replace_inputs=False, extensions=CLOUD_EXTENSIONS):
    """Refuse, before any (long) work, an output that a writer cannot write or must not: an extension
    not among `extensions`, a folder, an input file (any of `inputs`, or its sibling .normals; unless
    `may_replace_inputs` and `overwrite`), or an existing file without `overwrite`. `--overwrite` in
    the messages is the CLI's name for `overwrite`; `extensions=None` takes any."""
    if extensions is not None and os.path.splitext(output)[1].lower() not in extensions:
        raise ValueError(f"{output}: unsupported output extension; use one of {', '.join(extensions)}")
    # the same file, whatever the name: a symbolic or a hard link to an input is that input
    taken = {_file_id(p) for path in inputs if path for p in output_paths(path) + [path] if os.path.exists(p)}
    for path in output_paths(output):
        if os.path.isdir(path):
            raise IsADirectoryError(f"{path} is a folder; give a file name for the output")
        if os.path.exists(path) and _file_id(path) in taken and not (may_replace_inputs and overwrite):
            raise FileExistsError(f"{path} is an input (or its normals file); refusing to overwrite it. Choose "
                                  "another output" + (", or pass --overwrite to replace it" if may_replace_inputs else ""))
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} already exists; choose another output or pass --overwrite")
    check_can_write(output)


def _file_id(path):
    st = os.stat(path)
    return st.st_dev, st.st_ino


def check_can_write(path):
    """Refuse, before any work, a `path` whose folder cannot take a new file: its nearest existing
    folder (atomic_write makes the missing ones) is a file, or creating a file there fails. That is
    tried with a temporary file, since permission bits do not tell (root, read-only mounts, /proc)."""
    folder = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(folder):
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise NotADirectoryError(f"{folder} is a file, not a folder; choose another path than {path}")
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise PermissionError(f"{folder}: cannot write {os.path.basename(path)} there ({e.strerror}); "
                              "choose another folder") from None


def write_point_cloud(path, points, normals=None, overwrite=False):
    """Write a cloud in the format its extension names (.ply binary, .xyz/.txt/.pts text, .npy, .npz),
    coordinates as precise as given (float32 where it keeps them, else float64). Text formats put
    normals in a PCPNet-style sibling `.normals` file for .xyz, in columns 4-6 else. An .xyz written
    without normals refuses (or, with `overwrite`, removes) the sibling `.normals` that would be read
    back as its normals; replacing an .xyz pair, or an .xyz whose old .normals goes, leaves the old
    cloud, none, or the new when interrupted."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in CLOUD_EXTENSIONS:
        raise ValueError(f"{path}: unknown point-cloud extension {ext!r}; use one of {', '.join(CLOUD_EXTENSIONS)}")
    points = coordinate_dtype(points)
    normals = None if normals is None else np.asarray(normals, dtype=np.float32)
    _check_cloud(path, points, normals)
    why = _not_unit(normals) if normals is not None and ext in (".txt", ".pts", ".npy") else None
    if why:  # columns 4-6 are read back as normals only when they are unit vectors (_normal_columns)
        warnings.warn(f"{path}: the normals are not unit vectors ({why}), so reading this file back will not take "
                      "columns 4-6 for normals; write .ply, .npz or .xyz to keep them as they are", stacklevel=2)
    # read_point_cloud takes an .xyz's sibling .normals for its normals: the pair writes one, and an
    # .xyz written without normals must not find an old one there
    sibling = os.path.splitext(path)[0] + ".normals"
    pair = ext == ".xyz" and normals is not None
    if not overwrite:
        for existing in output_paths(path):
            _refuse_existing(existing)  # before writing any file
    old_normals = overwrite and ext == ".xyz" and normals is None and os.path.isfile(sibling)
    cloud_mode = _file_mode(path)
    # the cloud goes first and comes back last: old, none, or new (never the old points without the
    # .normals removed below, nor the old points with the pair's new one)
    if (pair or old_normals) and os.path.isfile(path):
        os.remove(path)
    if old_normals:
        os.remove(sibling)
    if ext == ".ply":
        _write_checked_ply(path, points, normals, binary=True, overwrite=overwrite)
    elif ext == ".xyz":
        if normals is not None:
            write_text_array(output_paths(path)[1], normals, fmt="%.9g", overwrite=overwrite)
        write_text(path, _table_text(points, None), overwrite=overwrite)
    elif ext in (".txt", ".pts"):
        write_text(path, _table_text(points, normals), overwrite=overwrite)
    elif ext == ".npy":
        table = points if normals is None else np.concatenate([points, normals.astype(points.dtype)], 1)
        atomic_write(path, lambda f: np.save(f, table), overwrite=overwrite)
    else:  # .npz
        arrays = {"points": points} if normals is None else {"points": points, "normals": normals}
        atomic_write(path, lambda f: np.savez(f, **arrays), overwrite=overwrite)
    os.chmod(path, cloud_mode)  # what a replaced cloud had, also where it was removed first

"""Triangle meshes (OFF, OBJ, PLY) and PCPNet's sampling recipe: uniform area-weighted samples whose
ground-truth normal is the normal of the face each sample lies on, optionally thinned by a density
function applied per point (sample uniformly, keep with probability rho(p))."""
import os

import numpy as np

from ..io import CloudFormatError, read_ply


def _content_lines(path, comment="#"):
    with open(path, "r", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            text = line.split(comment, 1)[0].strip()
            if text:
                yield lineno, text


def _fan_triangulate(polygons, path):
    tris = []
    for lineno, poly in polygons:
        if len(poly) < 3:
            raise CloudFormatError(f"{path}, line {lineno}: a face needs at least 3 vertices, got {len(poly)}")
        for j in range(1, len(poly) - 1):
            tris.append((poly[0], poly[j], poly[j + 1]))
    return np.array(tris, dtype=np.int64).reshape(-1, 3)


def read_off(path):
    lines = list(_content_lines(path))
    if not lines or not lines[0][1].split()[0].endswith("OFF"):
        raise CloudFormatError(f"{path}, line 1: not an OFF file (first word must be OFF)")
    head = lines[0][1].split()
    body = lines[1:]
    if len(head) == 1:  # counts on their own line
        if not body:
            raise CloudFormatError(f"{path}: the OFF file ends before its vertex/face counts")
        counts_line, body = body[0], body[1:]
        counts = counts_line[1].split()
    else:
        counts_line, counts = lines[0], head[1:]
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise CloudFormatError(f"{path}, line {counts_line[0]}: expected 'vertices faces edges' counts, "
                               f"got {counts_line[1][:60]!r}") from None
    if len(body) < nv + nf:
        raise CloudFormatError(f"{path}: declares {nv} vertices and {nf} faces but has only {len(body)} data lines")
    vertices = np.empty((nv, 3), dtype=np.float64)
    for i, (lineno, text) in enumerate(body[:nv]):
        fields = text.split()
        try:
            vertices[i] = [float(x) for x in fields[:3]]
        except ValueError:
            raise CloudFormatError(f"{path}, line {lineno}: vertex {i} is not three numbers: {text[:60]!r}") from None
        if len(fields) < 3:
            raise CloudFormatError(f"{path}, line {lineno}: vertex {i} has {len(fields)} coordinates, expected 3")
    polygons = []
    for lineno, text in body[nv:nv + nf]:
        fields = text.split()
        try:
            n = int(fields[0])
            polygons.append((lineno, [int(x) for x in fields[1:1 + n]]))
        except ValueError:
            raise CloudFormatError(f"{path}, line {lineno}: malformed face {text[:60]!r}") from None
        if len(polygons[-1][1]) != n:
            raise CloudFormatError(f"{path}, line {lineno}: face declares {n} vertices but lists {len(polygons[-1][1])}")
    return vertices, _fan_triangulate(polygons, path)


def read_obj(path):
    vertices, polygons = [], []
    for lineno, text in _content_lines(path):
        fields = text.split()
        try:
            if fields[0] == "v":
                vertices.append([float(x) for x in fields[1:4]])
                if len(vertices[-1]) != 3:
                    raise ValueError
            elif fields[0] == "f":
                # "f a/b/c ...": the vertex index is before the first slash; negative = relative.
                idx = [int(x.split("/")[0]) for x in fields[1:]]
                polygons.append((lineno, [i - 1 if i > 0 else len(vertices) + i for i in idx]))
        except ValueError:
            raise CloudFormatError(f"{path}, line {lineno}: malformed {fields[0]!r} record {text[:60]!r}") from None
    if not vertices:
        raise CloudFormatError(f"{path}: the OBJ file has no 'v' vertex lines")
    return np.array(vertices, dtype=np.float64), _fan_triangulate(polygons, path)


def read_ply_mesh(path):
    data = read_ply(path)
    if "vertex" not in data or "face" not in data:
        raise CloudFormatError(f"{path}: a PLY mesh needs 'vertex' and 'face' elements (has {', '.join(data)})")
    v = data["vertex"]
    vertices = np.stack([np.asarray(v[c], dtype=np.float64) for c in "xyz"], 1)
    faces = data["face"]
    key = next((k for k in ("vertex_indices", "vertex_index") if k in faces), None)
    if key is None:
        raise CloudFormatError(f"{path}: the face element has no 'vertex_indices' list")
    faces = faces[key]
    if isinstance(faces, np.ndarray):
        return vertices, faces.astype(np.int64)
    return vertices, _fan_triangulate([(i, list(f)) for i, f in enumerate(faces)], path)


_READERS = {".off": read_off, ".obj": read_obj, ".ply": read_ply_mesh}
MESH_EXTENSIONS = tuple(_READERS)  # what read_mesh reads itself


def read_mesh(path):
    """Read a triangle mesh (.off, .obj, .ply; polygons are fan-triangulated). Returns
    (vertices float64 (V, 3), faces int64 (F, 3)), checked for index range and finiteness."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such mesh file")
    ext = os.path.splitext(path)[1].lower()
    if ext not in _READERS:
        raise CloudFormatError(f"{path}: unknown mesh extension {ext!r}; use .off, .obj or .ply")
    vertices, faces = _READERS[ext](path)
    if len(faces) == 0:
        raise CloudFormatError(f"{path}: the mesh has no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise CloudFormatError(f"{path}: face indices span [{faces.min()}, {faces.max()}] but there are "
                               f"{len(vertices)} vertices")
    if not np.isfinite(vertices).all():
        raise CloudFormatError(f"{path}: some vertex coordinates are NaN or Inf")
    return vertices, faces


def face_geometry(vertices, faces):
    """Per-face doubled-area cross products -> (unit normals (F, 3), areas (F,)). Written with
    explicit component arithmetic so the result is bit-identical on every platform."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    u, v = b - a, c - a
    cross = np.stack([u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
                      u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
                      u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]], 1)
    length = np.sqrt(cross[:, 0] * cross[:, 0] + cross[:, 1] * cross[:, 1] + cross[:, 2] * cross[:, 2])
    normals = cross / np.where(length > 0, length, 1.0)[:, None]
    return normals, 0.5 * length


def sample_faces(vertices, faces, count, rng):
    """`count` uniform area-weighted samples: (points (count, 3), face normals, face indices)."""
    normals, areas = face_geometry(vertices, faces)
    cdf = np.cumsum(areas)
    if not cdf[-1] > 0:
        raise ValueError("the mesh has zero total area; nothing to sample")
    u = rng.random(count) * cdf[-1]
    face = np.minimum(np.searchsorted(cdf, u, side="right"), len(faces) - 1)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)  # uniform on the triangle: (1 - s) a + s (1 - r2) b + s r2 c
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], 1)
    tri = vertices[faces[face]]
    points = w[:, 0:1] * tri[:, 0] + w[:, 1:2] * tri[:, 1] + w[:, 2:3] * tri[:, 2]
    return points, normals[face], face


def sample_with_density(sample_fn, count, rng, density=None):
    """Draw `count` samples from `sample_fn(m, rng) -> (points, normals)` (which may return fewer
    than m, e.g. after rejection), each kept with probability density(points) in [0, 1] (None keeps
    everything). Batches of `count` are drawn until `count` are kept."""
    kept_p, kept_n, have = [], [], 0
    for _ in range(10_000):
        points, normals = sample_fn(count, rng)[:2]
        if density is not None:
            keep = rng.random(len(points)) < density(points)
            points, normals = points[keep], normals[keep]
        kept_p.append(points)
        kept_n.append(normals)
        have += len(points)
        if have >= count:
            return np.concatenate(kept_p)[:count], np.concatenate(kept_n)[:count]
    raise ValueError("the sampler or density function keeps almost no samples; use densities in (0, 1]")


def sample_mesh(vertices, faces, count, rng, density=None):
    """PCPNet's recipe on a mesh: returns (points float64 (count, 3), face normals (count, 3))."""
    return sample_with_density(lambda m, g: sample_faces(vertices, faces, m, g), count, rng, density)

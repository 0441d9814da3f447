"""Pictures to look at: a cloud coloured by its normals, the per-point angle error against ground
truth, and a shaded mesh. Plain matplotlib with the Agg backend (`pip install msecnet[viz]`), so it
works on headless machines. Clouds are drawn as z-buffered splats (a 3-D scatter lets the far side
show through); huge inputs are subsampled (clouds) or vertex-clustered (meshes) to keep a render
within seconds."""
import os

import numpy as np

from ..evaluation.metrics import angle_errors
from ..io import atomic_write
from ..utils import pyplot
from .orient import _as_numpy

# (elevation, azimuth) in degrees: two opposite sides, so that no part of a closed shape is hidden.
DEFAULT_VIEWS = ((20.0, -60.0), (20.0, 120.0))
# Rotations that bring the named "up" axis to matplotlib's vertical z (PCPNet shapes and most meshes
# are y-up, scans usually z-up).
_UP = {"z": np.eye(3), "y": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
       "x": np.array([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]])}


def normal_colors(normals):
    """RGB in [0, 1] from unit normals: (n + 1) / 2, the usual normal-map colouring."""
    unit = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return np.clip((unit + 1.0) / 2.0, 0.0, 1.0)


def render_normals(path, points, normals, title=None, up="y", views=DEFAULT_VIEWS, max_points=300_000, seed=0):
    """PNG of the cloud coloured by normal direction, one panel per view; `up` names the axis
    drawn vertical."""
    pts, nrm = _pair(points, normals)
    keep = _subsample(len(pts), max_points, seed)
    plt = pyplot()
    fig, axes = _figure(plt, len(views), title or f"normals ({len(pts):,} points)")
    for ax, view in zip(axes, views):
        _draw_cloud(ax, _upright(pts[keep], up), normal_colors(nrm[keep]), view)
    _save(plt, fig, path)


def render_error(path, points, normals, reference, oriented=False, title=None, up="y", views=DEFAULT_VIEWS,
                 vmax=60.0, max_points=300_000, seed=0):
    """PNG of the per-point angle error (degrees) against `reference`, with a colour bar and the
    RMSE over all points in the title; errors above `vmax` share the top colour."""
    if not 0 < vmax < np.inf:  # 0, NaN or inf would give a one-colour picture, a negative one matplotlib's error
        raise ValueError(f"vmax (--max-error) must be a positive, finite number of degrees, got {vmax!r}")
    pts, nrm = _pair(points, normals)
    _, ref = _pair(points, reference)
    err = angle_errors(nrm, ref, oriented)
    rmse = float(np.sqrt(np.mean(err ** 2)))
    keep = _subsample(len(pts), max_points, seed)
    plt = pyplot()
    kind = "oriented" if oriented else "unoriented"
    fig, axes = _figure(plt, len(views), title or f"{kind} angle error, RMSE {rmse:.2f}° ({len(pts):,} points)")
    cmap, norm = plt.get_cmap("inferno"), plt.Normalize(0.0, vmax)
    for ax, view in zip(axes, views):
        _draw_cloud(ax, _upright(pts[keep], up), cmap(norm(err[keep])), view)
    mappable = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    bar = fig.colorbar(mappable, ax=list(axes), shrink=0.7, pad=0.02, extend="max")
    bar.set_label("angle error (degrees)")
    _save(plt, fig, path)
    return rmse


def render_mesh(path, vertices, faces, title=None, up="y", views=DEFAULT_VIEWS, max_faces=150_000):
    """PNG of a triangle mesh with flat Lambertian shading; meshes above `max_faces` are simplified
    by vertex clustering first (drawing cost grows with the face count)."""
    verts = _as_numpy("vertices", vertices)
    faces = np.asarray(faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"faces must be a non-empty (f, 3) integer array, got shape {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise ValueError(f"faces refer to vertices outside [0, {len(verts) - 1}]")
    total = len(faces)
    verts, faces = cluster_vertices(_upright(verts, up), faces, max_faces)
    plt = pyplot()
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    fig, axes = _figure(plt, len(views), title or f"mesh ({total:,} triangles)", projection="3d")
    tris = verts[faces]
    face_n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    face_n /= np.maximum(np.linalg.norm(face_n, axis=1, keepdims=True), 1e-300)
    base = np.array([0.62, 0.70, 0.82])
    for ax, view in zip(axes, views):
        light = _view_light(view)
        shade = 0.25 + 0.75 * np.abs(face_n @ light)  # two-sided: a wrongly oriented face still shows
        colors = np.clip(shade[:, None] * base, 0, 1)
        ax.add_collection3d(Poly3DCollection(tris, facecolors=colors, edgecolors="none", linewidths=0))
        _frame(ax, verts, view)
    _save(plt, fig, path)


def cluster_vertices(vertices, faces, max_faces):
    """Simplify a mesh by merging the vertices in each cell of a uniform grid (Rossignac & Borrel)
    until at most about `max_faces` triangles remain; collapsed and duplicate faces are dropped."""
    if len(faces) <= max_faces:
        return vertices, faces
    lo, hi = vertices.min(0), vertices.max(0)
    cells = int(np.sqrt(max_faces / 2))  # a surface across an m^3 grid keeps on the order of m^2 faces
    while True:
        size = (hi - lo).max() / cells
        key = np.floor((vertices - lo) / size).astype(np.int64)
        _, cell_of, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        cell_of = cell_of.reshape(-1)
        merged = cell_of[faces]
        ok = (merged[:, 0] != merged[:, 1]) & (merged[:, 1] != merged[:, 2]) & (merged[:, 0] != merged[:, 2])
        merged = np.unique(np.sort(merged[ok], axis=1), axis=0) if ok.any() else merged[ok]
        if len(merged) <= max_faces or cells <= 8:
            break
        cells = int(cells * 0.85)
    centroids = np.zeros((len(counts), 3))
    np.add.at(centroids, cell_of, vertices)
    return centroids / counts[:, None], merged


def _pair(points, normals):
    pts, nrm = _as_numpy("points", points), _as_numpy("normals", normals)
    if pts.shape != nrm.shape:
        raise ValueError(f"points {pts.shape} and normals {nrm.shape} must have the same shape (n, 3)")
    return pts, nrm


def _upright(pts, up):
    if up not in _UP:
        raise ValueError(f"up must be one of {', '.join(_UP)}, got {up!r}")
    return pts @ _UP[up].T


def _subsample(n, max_points, seed):
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, max_points, replace=False))


def _figure(plt, num_views, title, projection=None):
    fig = plt.figure(figsize=(5.0 * num_views + 1.0, 5.2), dpi=130)
    axes = [fig.add_subplot(1, num_views, i + 1, projection=projection) for i in range(num_views)]
    fig.suptitle(title)
    fig.subplots_adjust(left=0.0, right=0.92, bottom=0.0, top=0.92, wspace=0.0)
    return fig, axes


def _draw_cloud(ax, pts, colors, view, pixels=640):
    """Draw the cloud as z-buffered square splats seen from `view` (orthographic), so the far side
    never shows through the near one, then show the image on `ax`."""
    toward_camera, right, screen_up = _camera(view)
    centre = (pts.min(0) + pts.max(0)) / 2
    radius = max(float(np.linalg.norm(pts - centre, axis=1).max()), 1e-12)
    pixel = 2.04 * radius / pixels
    rel = pts - centre
    col = np.floor((rel @ right + 1.02 * radius) / pixel).astype(np.int64)
    row = np.floor((1.02 * radius - rel @ screen_up) / pixel).astype(np.int64)
    depth = rel @ toward_camera
    r = _splat_radius(pts, pixel)
    offsets = np.arange(-r, r + 1)
    dr, dc = (a.reshape(-1) for a in np.meshgrid(offsets, offsets, indexing="ij"))
    rows = (row[:, None] + dr[None, :]).reshape(-1)
    cols = (col[:, None] + dc[None, :]).reshape(-1)
    owner = np.repeat(np.arange(len(pts)), len(dr))
    inside = (rows >= 0) & (rows < pixels) & (cols >= 0) & (cols < pixels)
    rows, cols, owner = rows[inside], cols[inside], owner[inside]
    # Nearest splat per pixel: sort by pixel, then by depth (nearest first), keep each pixel's first.
    flat = rows * pixels + cols
    order = np.lexsort((-depth[owner], flat))
    flat, owner = flat[order], owner[order]
    first = np.concatenate([[True], flat[1:] != flat[:-1]])
    image = np.ones((pixels * pixels, 3))
    image[flat[first]] = colors[owner[first], :3]
    ax.imshow(image.reshape(pixels, pixels, 3), interpolation="antialiased")
    ax.set_axis_off()


def _splat_radius(pts, pixel, sample=20000):
    """Splat half-width in pixels from the point spacing (the median distance to the nearest other
    point, over a sample), so that neighbouring splats overlap and hide the far side: random samples
    leave gaps, hence 1.5 spacings. Sparse clouds need wide splats: a count of pixel-sized voxels
    cannot see a spacing above one pixel."""
    from scipy.spatial import cKDTree

    # copies and near-copies of a point (closer than a quarter pixel) count once: the spacing is the surface's
    quarter = pixel / 4
    pts = (np.unique(np.floor((pts - pts.min(0)) / quarter), axis=0) + 0.5) * quarter
    tree = cKDTree(pts)
    probe = pts[np.random.default_rng(0).choice(len(pts), min(sample, len(pts)), replace=False)]
    distance = tree.query(probe, 2)[0][:, 1]
    spacing = float(np.median(distance)) if len(pts) > 1 else pixel
    return int(np.clip(np.ceil(1.5 * spacing / pixel), 1, _MAX_SPLAT))


_MAX_SPLAT = 24  # pixels: a few thousand points on a 640-pixel view need ~20


def _camera(view):
    """Unit vectors towards the camera, screen right and screen up for matplotlib's (elev, azim)."""
    elev, azim = np.radians(view[0]), np.radians(view[1])
    toward_camera = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
    right = np.cross([0.0, 0.0, 1.0], toward_camera)
    right /= max(np.linalg.norm(right), 1e-12)
    return toward_camera, right, np.cross(toward_camera, right)


def _frame(ax, pts, view):
    """Equal scale on all axes around the shape, no axis clutter. The limits reach the farthest point
    from the centre in every direction, so no view cuts a corner off (half the largest extent did,
    for a box seen obliquely)."""
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    half = max(float(np.linalg.norm(pts - centre, axis=1).max()), 1e-12)
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1), zoom=1.3)
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_axis_off()


def _view_light(view):
    """A light above and to the left of the camera, so shading reads the same in every view."""
    toward_camera, right, screen_up = _camera(view)
    light = toward_camera + 0.5 * screen_up - 0.4 * right
    return light / np.linalg.norm(light)


def _save(plt, fig, path):
    """Atomically, as msecnet.io writes (the CLI refuses an existing output before drawing)."""
    try:
        fmt = os.path.splitext(os.fspath(path))[1][1:].lower() or "png"
        atomic_write(path, lambda f: fig.savefig(f, format=fmt), overwrite=True)
    finally:
        plt.close(fig)

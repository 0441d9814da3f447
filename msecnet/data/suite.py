"""The PCPNet-like suite (see the project's DATA.md): meshes from Debian's libcgal-demo plus analytic
shapes with exact normals, sampled with PCPNet's recipe into PCPNet's file layout and list files.
It is a substitute benchmark; never call it PCPNet.

Every cloud has its own seed, derived from its name, so any cloud can be regenerated alone and the
suite is bit-identical wherever it is generated (given the same meshes, checked by sha256).
"""
import hashlib
import json
import math
import os
import shutil
import subprocess
import tarfile
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from .. import io
from ..utils import file_sha256, progress
from .mesh import face_geometry, read_mesh, sample_faces, sample_with_density

SUITE_VERSION = 1
N_POINTS = 100_000
N_EVAL = 5_000
NOISE_LEVELS = (0.01, 0.05, 0.1)
RHO_MIN = 0.1          # density variants: lowest acceptance probability (chosen once, never tuned)
STRIPE_SLABS = 8       # striped variant: equal slabs along the longest bbox axis, alternating 1 / RHO_MIN
NORMALIZED_SIDE = 2.0  # every shape is centred and scaled so its longest bbox side is this long

CGAL_PACKAGE = "libcgal-demo"
CGAL_DATA_MEMBER = "usr/share/doc/libcgal-dev/data.tar.gz"
# sha256 of the meshes in Debian bookworm's libcgal-demo 5.5.1-2: a different package version may
# change a mesh, and then the suite is no longer bit-identical to the published one.
CGAL_MESH_SHA256 = {
    "ChineseDragon-10kv": "f633bdfaac7a0f99e0fab668c34862f0c26f341cfdb4665bab282d79b788db02",
    "armadillo": "6f7f3ca1abc506569466b72f2f59d49493a284e7376d7a7e23c08115ec8cec4e",
    "bear": "058f6ce62635e5f86958adea9706a8dca3ebe4fae76a0d32b8318d107d40bda6",
    "blade": "088832ae983887c8ed7a3eaf1993eff172edcf35adc2811f9237b635fb2d2798",
    "bull": "5c7b9631f8c278c12b30c0eea0b72da871504674516daf7d7eaaf5fa4154224a",
    "bunny00": "ab651cb04955c161efaeb079035a1e5e1f0e0d1f816a2df67beaea68f393ff2b",
    "camel": "9ac960a9fee27e6fcc6baaa2340260834625084ee20f4a97194212404e650a22",
    "cheese": "713ace843a5f0a8cc78a16ed0cedd5a5a0a2897d4bff02ac833a3b7e9382efb4",
    "couplingdown": "01fc9017b44a803b1130f8f5d51f0c7d8bbfa27b908f5166c498fe21e57f2284",
    "diplodocus": "661fdac29eca4b205e354da112b3cbfd08dcfae07df989234b71421e62521c96",
    "fandisk_large": "afd1fda7ca6b7175945d329c365d18f52da50987b8957b58e6f1fb3c07f5555f",
    "femur": "75d208fabf7a7b134cfcf2171bad68c331e3bff55309ffe38a01a7b31352fbc6",
    "homer": "99396cceb6f97e9681545d5c718d4ed87da3ceb78d22afb0218d570e9f0a0873",
    "knot2": "6c90e93f1a966abd73847d40909a90c0b2067affdd471a27b50c2d4416142c06",
    "lion": "5749c7a8d89a7fbda350e842c6b5f233595ea6e6201604087219325af9c82070",
    "man": "9f04482c1028de539f02319c476d6c95141e9fbc389e9d469041ab63096de5d4",
    "mannequin-devil": "9424b7132b58766984051fb7757543e88972f91fe7e9565d4e5b715b204f74a5",
    "mech-holes-shark": "2ad3d8fb970b319eb8a32040664c25d4e01370f20ad57f4fde5c63fef3b6cca9",
    "rotor_small": "4bb13c727456322d90aa21cf5270de83bde77435ea1c77ab1e264e1e1800bed2",
    "triceratops": "0fb444933884486a09eb4329a832f15ab792590f2a5bb75385d157e654ddbf5c",
    "turbine": "8ae52b6b325a05e0755983706ab55aba0f42d3ea0569dd29b33cdcb16c20f4c8",
}

TRAIN_MESHES = ("fandisk_large", "armadillo", "bunny00", "ChineseDragon-10kv", "blade", "mannequin-devil", "camel")
TRAIN_ANALYTIC = ("boxunion_analytic",)
TEST_MESHES = ("turbine", "mech-holes-shark", "cheese", "rotor_small", "couplingdown", "knot2", "bull", "lion",
               "bear", "diplodocus", "man", "homer", "triceratops", "femur")
TEST_ANALYTIC = ("sphere_analytic", "cylinder_analytic", "sheet_analytic", "torus_analytic", "icosahedron_analytic")
VALIDATION_TAG = "_val"  # validation clouds: the training shapes again, under a new name = fresh seeds

# variant suffix (PCPNet's naming) -> how the cloud is made
VARIANTS = {"": ("clean", None)}
VARIANTS.update({f"_noise_white_{x:.2e}": ("noise", x) for x in NOISE_LEVELS})
VARIANTS.update({"_ddist_minmax": ("gradient", None), "_ddist_minmax_layers": ("striped", None)})
NOISE_SUFFIXES = tuple(s for s, (kind, _) in VARIANTS.items() if kind in ("clean", "noise"))
DENSITY_SUFFIXES = ("_ddist_minmax", "_ddist_minmax_layers")

# the 6 test lists of the protocol (MSECNet.md section 6), in the paper's column order
TEST_LISTS = (("testset_no_noise", ""), ("testset_low_noise", "_noise_white_1.00e-02"),
              ("testset_med_noise", "_noise_white_5.00e-02"), ("testset_high_noise", "_noise_white_1.00e-01"),
              ("testset_vardensity_striped", "_ddist_minmax_layers"),
              ("testset_vardensity_gradient", "_ddist_minmax"))


# ------------------------------------------------------------------------------------------ seeds
def cloud_seed(cloud_name, salt=f"msecnet-suite-v{SUITE_VERSION}"):
    """A 64-bit seed from the cloud's name: same name, same cloud, on any machine."""
    return int.from_bytes(hashlib.sha256(f"{salt}/{cloud_name}".encode()).digest()[:8], "little")


def size_tag(n_points):
    return f"{n_points // 1000}k" if n_points % 1000 == 0 else str(n_points)


# ------------------------------------------------------------------------------- analytic shapes
def _unit(v):
    return v / np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])[:, None]


def _sphere(m, rng):
    p = _unit(rng.standard_normal((m, 3)))
    return p, p.copy()


def _cylinder(m, rng, radius=0.5, height=2.0):
    """Closed cylinder along z (side and both caps, by area)."""
    side, cap = 2 * math.pi * radius * height, math.pi * radius * radius
    part = rng.random(m) * (side + 2 * cap)
    angle = rng.random(m) * 2 * math.pi
    t = rng.random(m)
    on_side = part < side
    r = np.where(on_side, radius, radius * np.sqrt(t))
    top = part >= side + cap
    z = np.where(on_side, (t - 0.5) * height, np.where(top, 0.5 * height, -0.5 * height))
    points = np.stack([r * np.cos(angle), r * np.sin(angle), z], 1)
    normals = np.where(on_side[:, None], np.stack([np.cos(angle), np.sin(angle), np.zeros(m)], 1),
                       np.stack([np.zeros(m), np.zeros(m), np.where(top, 1.0, -1.0)], 1))
    return points, normals


_SHEET_A, _SHEET_FX, _SHEET_FY = 0.15, 2.0, 3.0


def _sheet(m, rng):
    """Open height field z = A sin(2x) cos(3y) over [-1, 1]^2, area-uniform by rejection."""
    x, y = rng.random(m) * 2 - 1, rng.random(m) * 2 - 1
    fx = _SHEET_A * _SHEET_FX * np.cos(_SHEET_FX * x) * np.cos(_SHEET_FY * y)
    fy = -_SHEET_A * _SHEET_FY * np.sin(_SHEET_FX * x) * np.sin(_SHEET_FY * y)
    element = np.sqrt(1 + fx * fx + fy * fy)
    bound = math.sqrt(1 + (_SHEET_A * _SHEET_FX) ** 2 + (_SHEET_A * _SHEET_FY) ** 2)
    keep = rng.random(m) * bound < element
    z = _SHEET_A * np.sin(_SHEET_FX * x) * np.cos(_SHEET_FY * y)
    points = np.stack([x, y, z], 1)[keep]
    normals = _unit(np.stack([-fx, -fy, np.ones(m)], 1)[keep])
    return points, normals


def _torus(m, rng, big=1.0, small=0.35):
    u, v = rng.random(m) * 2 * math.pi, rng.random(m) * 2 * math.pi
    keep = rng.random(m) * (big + small) < big + small * np.cos(v)  # area element ∝ R + r cos v
    u, v = u[keep], v[keep]
    ring = big + small * np.cos(v)
    points = np.stack([ring * np.cos(u), ring * np.sin(u), small * np.sin(v)], 1)
    normals = np.stack([np.cos(v) * np.cos(u), np.cos(v) * np.sin(u), np.sin(v)], 1)
    return points, normals


def icosahedron_mesh():
    phi = (1 + math.sqrt(5)) / 2
    v = []
    for a in (-1, 1):
        for b in (-phi, phi):
            v += [(0, a, b), (a, b, 0), (b, 0, a)]
    v = np.array(v, dtype=np.float64)
    d = np.linalg.norm(v[:, None] - v[None], axis=2)
    edge = np.isclose(d, 2.0)
    faces = [(i, j, k) for i in range(12) for j in range(i + 1, 12) for k in range(j + 1, 12)
             if edge[i, j] and edge[j, k] and edge[i, k]]
    faces = np.array(faces, dtype=np.int64)
    normals, _ = face_geometry(v, faces)
    inward = (normals * v[faces].mean(1)).sum(1) < 0
    faces[inward] = faces[inward][:, ::-1]
    return v, faces


_BOXES = np.array([[[-1.0, -0.6, -0.4], [1.0, 0.6, 0.4]],
                   [[-0.35, -1.0, -0.25], [0.35, 1.0, 0.25]],
                   [[0.25, -0.3, -0.8], [0.85, 0.3, 0.9]]])


def _box_mesh(lo, hi):
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return corners, np.array(faces, dtype=np.int64)


def _box_union(m, rng):
    """Surface of a union of three boxes: box faces sampled by area, samples strictly inside another
    box dropped (they are not on the union's boundary); normal = the box face's."""
    meshes = [_box_mesh(lo, hi) for lo, hi in _BOXES]
    vertices = np.concatenate([v for v, _ in meshes])
    faces = np.concatenate([f + 8 * i for i, (_, f) in enumerate(meshes)])
    points, normals, face = sample_faces(vertices, faces, m, rng)
    owner = face // 12
    inside_other = np.zeros(m, dtype=bool)
    for i, (lo, hi) in enumerate(_BOXES):
        inside = ((points > lo) & (points < hi)).all(1)
        inside_other |= inside & (owner != i)
    return points[~inside_other], normals[~inside_other]


def _icosahedron(m, rng, _mesh=icosahedron_mesh()):
    return sample_faces(*_mesh, m, rng)[:2]


ANALYTIC_SHAPES = {"sphere_analytic": _sphere, "cylinder_analytic": _cylinder, "sheet_analytic": _sheet,
                   "torus_analytic": _torus, "icosahedron_analytic": _icosahedron, "boxunion_analytic": _box_union}


# ------------------------------------------------------------------------------------- variants
def density_function(kind, bbox_lo, bbox_hi, rho_min=RHO_MIN, slabs=STRIPE_SLABS):
    """rho(p) along the longest bbox axis: 'gradient' falls linearly 1 -> rho_min, 'striped'
    alternates 1 / rho_min over `slabs` equal slabs."""
    axis = int(np.argmax(bbox_hi - bbox_lo))
    lo, span = bbox_lo[axis], bbox_hi[axis] - bbox_lo[axis]

    def rho(points):
        t = np.clip((points[:, axis] - lo) / span, 0.0, 1.0)
        if kind == "gradient":
            return 1.0 - (1.0 - rho_min) * t
        slab = np.minimum(np.floor(t * slabs), slabs - 1).astype(np.int64)
        return np.where(slab % 2 == 0, 1.0, rho_min)

    return rho


def make_variant(sample_fn, bbox, suffix, n_points, rng):
    """One cloud of the given variant: (points float64, normals). Noise is uniform U(-X/2, X/2)
    times the longest side of the pre-noise cloud's bbox; normals stay the pre-noise ones."""
    kind, level = VARIANTS[suffix]
    density = density_function(kind, *bbox) if kind in ("gradient", "striped") else None
    points, normals = sample_with_density(sample_fn, n_points, rng, density)
    if kind == "noise":
        side = float((points.max(0) - points.min(0)).max())
        points = points + (rng.random(points.shape) - 0.5) * (level * side)
    return points, normals


def normalize_mesh(vertices):
    """Centre the mesh's bbox at the origin and scale its longest side to NORMALIZED_SIDE."""
    lo, hi = vertices.min(0), vertices.max(0)
    return (vertices - (lo + hi) / 2) * (NORMALIZED_SIDE / float((hi - lo).max()))


def mesh_source(vertices, faces):
    """(sample_fn, bbox) of a mesh for make_variant."""
    def sample_fn(m, rng):
        return sample_faces(vertices, faces, m, rng)[:2]
    return sample_fn, (vertices.min(0), vertices.max(0))


def analytic_source(name):
    fn = ANALYTIC_SHAPES[name]
    pilot = fn(20_000, np.random.Generator(np.random.PCG64(0)))[0]  # only for the bbox of rho
    return fn, (pilot.min(0), pilot.max(0))


def make_cloud(source, suffix, n_points, n_eval, seed):
    """points float32, normals float32 (unit), pidx int64 of one cloud from its seed."""
    rng = np.random.Generator(np.random.PCG64(seed))
    points, normals = make_variant(*source, suffix, n_points, rng)
    pidx = np.sort(rng.choice(n_points, size=min(n_eval, n_points), replace=False)).astype(np.int64)
    return points.astype(np.float32), _unit(normals).astype(np.float32), pidx


# ---------------------------------------------------------------------------------- the meshes
def default_cache_dir():
    return os.environ.get("MSECNET_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "msecnet")


def _read_ar_members(path):
    """Members of a Debian package (an `ar` archive): {name: bytes}."""
    members = {}
    with open(path, "rb") as f:
        if f.read(8) != b"!<arch>\n":
            raise RuntimeError(f"{path} is not a Debian package (no ar signature)")
        while True:
            header = f.read(60)
            if len(header) < 60:
                break
            name = header[:16].decode().strip().rstrip("/")
            size = int(header[48:58].decode().strip())
            members[name] = f.read(size)
            if size % 2:
                f.read(1)
    return members


def extract_cgal_meshes(deb_path, out_dir, names):
    """Copy data/meshes/<name>.off of libcgal-demo's data.tar.gz out of the .deb into out_dir."""
    import io as _io
    members = _read_ar_members(deb_path)
    data_name = next((n for n in members if n.startswith("data.tar")), None)
    if data_name is None:
        raise RuntimeError(f"{deb_path} has no data.tar member")
    with tarfile.open(fileobj=_io.BytesIO(members[data_name]), mode="r:*") as outer:
        member = next((m for m in outer.getmembers() if m.name.lstrip("./") == CGAL_DATA_MEMBER), None)
        if member is None:
            raise RuntimeError(f"{deb_path} does not contain {CGAL_DATA_MEMBER}")
        inner_bytes = outer.extractfile(member).read()
    os.makedirs(out_dir, exist_ok=True)
    found = set()
    with tarfile.open(fileobj=_io.BytesIO(inner_bytes), mode="r:gz") as inner:
        for m in inner.getmembers():
            base = os.path.basename(m.name)
            stem = base[:-4] if base.endswith(".off") else None
            if stem in names and os.path.dirname(m.name).endswith("meshes") and m.isfile():
                data = inner.extractfile(m).read()
                io.atomic_write(os.path.join(out_dir, base), lambda f, d=data: f.write(d), overwrite=True)
                found.add(stem)
    missing = sorted(set(names) - found)
    if missing:
        raise RuntimeError(f"{deb_path}: the package lacks the meshes {', '.join(missing)}; "
                           "pass --meshes DIR with .off files of those names")


def fetch_cgal_meshes(cache_dir=None, names=None):
    """The suite's meshes, fetched with `apt-get download libcgal-demo` on first use and cached
    as <cache>/meshes/<name>.off (the .deb itself is deleted). Returns the mesh folder."""
    names = list(names or TRAIN_MESHES + TEST_MESHES)
    mesh_dir = os.path.join(cache_dir or default_cache_dir(), "meshes")
    if all(os.path.isfile(os.path.join(mesh_dir, n + ".off")) for n in names):
        return mesh_dir
    if shutil.which("apt-get") is None:
        raise RuntimeError("the suite's meshes come from Debian's libcgal-demo package, but apt-get is not "
                           "available here; on a Debian/Ubuntu machine run `apt-get download libcgal-demo`, "
                           "extract data/meshes/*.off from usr/share/doc/libcgal-dev/data.tar.gz and pass "
                           "that folder with --meshes DIR")
    os.makedirs(os.path.dirname(mesh_dir), exist_ok=True)
    with tempfile.TemporaryDirectory(dir=os.path.dirname(mesh_dir)) as tmp:
        result = subprocess.run(["apt-get", "download", CGAL_PACKAGE], cwd=tmp, capture_output=True, text=True)
        debs = [f for f in os.listdir(tmp) if f.endswith(".deb")]
        if result.returncode != 0 or not debs:
            raise RuntimeError(f"`apt-get download {CGAL_PACKAGE}` failed ({result.stderr.strip()[-300:]}); "
                               "run `apt-get update` first, or pass --meshes DIR with the .off files")
        extract_cgal_meshes(os.path.join(tmp, debs[0]), mesh_dir, names)
    return mesh_dir


def find_mesh(mesh_dir, name):
    for ext in (".off", ".obj", ".ply"):
        path = os.path.join(mesh_dir, name + ext)
        if os.path.isfile(path):
            return path
    raise FileNotFoundError(f"mesh {name!r} not found in {mesh_dir} (looked for {name}.off/.obj/.ply)")


# ----------------------------------------------------------------------------------- the suite
def suite_plan(n_points=N_POINTS):
    """Every cloud of the suite: [(cloud name, shape, suffix, split)] and the lists {name: [clouds]}."""
    tag = size_tag(n_points)
    clouds, lists = [], {}

    def add(shape, suffix, split):
        name = f"{shape}{tag}{suffix}"
        clouds.append((name, shape, suffix, split))
        return name

    train = TRAIN_MESHES + TRAIN_ANALYTIC
    test = TEST_MESHES + TEST_ANALYTIC
    lists["trainingset_whitenoise"] = [add(s, sfx, "train") for sfx in NOISE_SUFFIXES for s in train]
    lists["validationset_whitenoise"] = [add(s + VALIDATION_TAG, sfx, "validation")
                                         for sfx in NOISE_SUFFIXES for s in train]
    test_names = {}
    for list_name, sfx in TEST_LISTS:
        shapes = TEST_MESHES if sfx in DENSITY_SUFFIXES else test
        test_names[list_name] = [add(s, sfx, "test") for s in shapes]
    lists.update(test_names)
    lists["testset_all"] = [n for list_name, _ in TEST_LISTS for n in test_names[list_name]]
    return clouds, lists


def _base_shape(shape):
    return shape[:-len(VALIDATION_TAG)] if shape.endswith(VALIDATION_TAG) else shape


def _generate_one(job):
    name, shape, suffix, out_dir, mesh_path, n_points, n_eval, overwrite = job
    base = _base_shape(shape)
    if mesh_path is None:
        source = analytic_source(base)
    else:
        vertices, faces = read_mesh(mesh_path)
        source = mesh_source(normalize_mesh(vertices), faces)
    points, normals, pidx = make_cloud(source, suffix, n_points, n_eval, cloud_seed(name))
    return io.write_pcpnet_shape(out_dir, name, points, normals, pidx=pidx, overwrite=overwrite)


def make_suite(out_dir, meshes_dir=None, cache_dir=None, n_points=N_POINTS, n_eval=N_EVAL, jobs=None,
               shapes=None, overwrite=False, show_progress=True):
    """Generate the suite into out_dir (PCPNet layout + list/ + suite.json + README.md). Clouds whose
    files all exist are kept (resume); `shapes` restricts generation to those shape names."""
    start = time.time()
    _check_same_recipe(out_dir, n_points, n_eval, overwrite)
    planned, lists = suite_plan(n_points)
    clouds = planned
    if shapes:
        known = {_base_shape(s) for _, s, _, _ in clouds}
        unknown = set(shapes) - known
        if unknown:
            raise ValueError(f"unknown suite shapes {sorted(unknown)}; choose from {sorted(known)}")
        clouds = [c for c in clouds if _base_shape(c[1]) in shapes]
    needed = sorted({_base_shape(s) for _, s, _, _ in clouds if _base_shape(s) not in ANALYTIC_SHAPES})
    if needed and meshes_dir is None:
        meshes_dir = fetch_cgal_meshes(cache_dir, needed)
    meshes = {}
    for m in needed:
        path = find_mesh(meshes_dir, m)
        digest = file_sha256(path)
        expected = CGAL_MESH_SHA256.get(m)
        if expected != digest:
            print(f"msecnet: warning: {path} differs from libcgal-demo 5.5.1-2's {m} mesh; the suite will "
                  "not be bit-identical to the reference suite", flush=True)
        meshes[m] = {"file": os.path.basename(path), "sha256": digest, "expected_sha256": expected, "path": path}
    os.makedirs(out_dir, exist_ok=True)
    jobs_todo = []
    for name, shape, suffix, split in clouds:
        if overwrite or not _complete(out_dir, name):
            mesh = meshes.get(_base_shape(shape))
            # a cloud half-written by an interrupted run is our own output: replace it
            jobs_todo.append((name, shape, suffix, out_dir, mesh and mesh["path"], n_points, n_eval, True))
    workers = max(1, min(jobs or os.cpu_count() or 1, len(jobs_todo) or 1))
    bar = progress(total=len(jobs_todo), desc="make-suite", unit="cloud",
                   disable=None if show_progress else True)
    if workers == 1:
        for job in jobs_todo:
            _generate_one(job)
            bar.update(1)
    else:
        with ProcessPoolExecutor(workers) as pool:
            for _ in pool.map(_generate_one, jobs_todo):
                bar.update(1)
    bar.close()
    # the suite is also what earlier calls made here: `--shapes X` on an existing suite must not drop the
    # other shapes from the lists and suite.json
    recorded, recorded_meshes = _recorded(out_dir, {c[0] for c in planned}, {c[0] for c in clouds})
    made = {c[0] for c in clouds} | set(recorded)
    lists = {name: [n for n in names if n in made] for name, names in lists.items()}
    lists = {name: names for name, names in lists.items() if names}
    for list_name, names in lists.items():
        io.write_list(os.path.join(out_dir, "list", list_name + ".txt"), names, overwrite=True)
    manifest = _manifest(out_dir, clouds, lists, meshes, n_points, n_eval)
    manifest["clouds"] = {c[0]: manifest["clouds"].get(c[0]) or recorded[c[0]] for c in planned if c[0] in made}
    manifest["meshes"] = dict(recorded_meshes, **manifest["meshes"])
    manifest["generation_seconds"] = round(time.time() - start, 2)
    manifest["generated_now"] = len(jobs_todo)
    text = json.dumps(manifest, indent=1)
    io.atomic_write(os.path.join(out_dir, "suite.json"), lambda f: f.write(text.encode()), overwrite=True)
    readme = _readme(manifest)
    io.atomic_write(os.path.join(out_dir, "README.md"), lambda f: f.write(readme.encode()), overwrite=True)
    return manifest


def _check_same_recipe(out_dir, n_points, n_eval, overwrite):
    """A suite of another size in out_dir: its lists and suite.json would be rewritten to name only the
    new clouds (the old ones left unlisted on disk). Refused unless `overwrite` says to replace it."""
    old = {} if overwrite else _section(_earlier_manifest(out_dir), "recipe")
    if (old.get("points_per_cloud"), old.get("eval_indices")) not in ((n_points, n_eval), (None, None)):
        raise FileExistsError(f"{out_dir} holds a suite of {old.get('points_per_cloud')} points per cloud and "
                              f"{old.get('eval_indices')} evaluation indices, not {n_points} and {n_eval}: "
                              "generate into another folder, or pass --overwrite to replace it")


def _cloud_files(out_dir, name):
    """The files of a suite cloud (PCPNet layout; the suite writes no .curv)."""
    return [io.pcpnet_file(out_dir, name, f) for f in ("points", "normals", "pidx")]


def _complete(out_dir, name):
    return all(os.path.isfile(f) for f in _cloud_files(out_dir, name))


def _recorded(out_dir, planned, now):
    """({cloud: entry}, {shape: mesh}) of the suite.json an earlier call wrote in out_dir, for the planned
    clouds that this call did not make and whose files are all still there."""
    earlier = _earlier_manifest(out_dir)
    entries = {name: entry for name, entry in _section(earlier, "clouds").items()
               if name in planned and name not in now and isinstance(entry, dict) and _complete(out_dir, name)}
    shapes = {entry.get("shape") for entry in entries.values()}
    return entries, {shape: mesh for shape, mesh in _section(earlier, "meshes").items() if shape in shapes}


def _earlier_manifest(out_dir):
    """The suite.json an earlier call wrote in out_dir, or {} where there is none or it is damaged (it is
    rewritten from the clouds on disk)."""
    try:
        with open(os.path.join(out_dir, "suite.json")) as f:
            manifest = json.load(f)
    except (OSError, ValueError):  # ValueError: JSON and UTF-8 decoding
        return {}
    return manifest if isinstance(manifest, dict) else {}


def _section(manifest, key):
    value = manifest.get(key)
    return value if isinstance(value, dict) else {}


def recipe(n_points=N_POINTS, n_eval=N_EVAL):
    return {"points_per_cloud": n_points, "eval_indices": n_eval, "noise": "uniform U(-X/2, X/2) * longest bbox side "
            "of the pre-noise cloud, X in " + ", ".join(f"{x:g}" for x in NOISE_LEVELS),
            "density": f"per-point acceptance rho along the longest bbox axis; gradient: linear 1 -> {RHO_MIN}; "
                       f"striped: {STRIPE_SLABS} equal slabs alternating 1 / {RHO_MIN}",
            "rho_min": RHO_MIN, "stripe_slabs": STRIPE_SLABS, "normalized_longest_side": NORMALIZED_SIDE,
            "ground_truth": "normal of the sampled face (meshes) or exact analytic normal",
            "seed": f"sha256('msecnet-suite-v{SUITE_VERSION}/' + cloud name)[:8] little-endian, numpy PCG64"}


def _manifest(out_dir, clouds, lists, meshes, n_points, n_eval):
    r = recipe(n_points, n_eval)
    entries = {}
    for name, shape, suffix, split in clouds:
        files = {os.path.basename(p): file_sha256(p)
                 for p in _cloud_files(out_dir, name)}
        entries[name] = {"shape": _base_shape(shape), "variant": VARIANTS[suffix][0] + (
            f" {VARIANTS[suffix][1]:g}" if VARIANTS[suffix][1] else ""), "split": split,
            "seed": cloud_seed(name), "source": meshes[_base_shape(shape)]["file"] if _base_shape(shape) in meshes
            else "analytic", "files": files}
    return {"name": "msecnet PCPNet-like suite (a substitute benchmark, not PCPNet)", "version": SUITE_VERSION,
            "recipe": r, "meshes": {k: {kk: vv for kk, vv in v.items() if kk != "path"} for k, v in meshes.items()},
            "lists": {k: len(v) for k, v in lists.items()}, "clouds": entries}


def _readme(manifest):
    r = manifest["recipe"]
    lines = ["# msecnet PCPNet-like suite", "",
             "A substitute benchmark generated by `msecnet data make-suite`; it is **not** PCPNet. It mirrors",
             "PCPNet's file layout (`.xyz`, `.normals`, `.pidx`, `list/*.txt` with CRLF endings) and its recipe:", "",
             f"- {r['points_per_cloud']} points per cloud, {r['eval_indices']} evaluation indices (`.pidx`).",
             "- Clean: uniform area-weighted samples; ground truth = " + r["ground_truth"] + ".",
             "- Noise: " + r["noise"] + ".", "- Density: " + r["density"] + ".",
             f"- Shapes are centred and scaled to a longest bbox side of {r['normalized_longest_side']:g}.",
             "- Seeds: " + r["seed"] + ".", "",
             "Training shapes: " + ", ".join(TRAIN_MESHES + TRAIN_ANALYTIC) + ".",
             "Validation (model selection): the training shapes with fresh seeds (`" + VALIDATION_TAG + "` names).",
             "Test shapes: " + ", ".join(TEST_MESHES + TEST_ANALYTIC) + " (density variants for the meshes only).", "",
             "Meshes: Debian's libcgal-demo package (data/meshes/*.off); sha256 of each in `suite.json`, with",
             "the sha256 of every generated file.", "", "| list | clouds |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in manifest["lists"].items()]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ a user's mesh
def sample_user_mesh(mesh_path, out_dir, name=None, n_points=N_POINTS, n_eval=N_EVAL, variants=None,
                     normalize=False, salt="msecnet-sample", overwrite=False):
    """The suite's recipe on a user's mesh: writes <name><suffix> clouds (PCPNet layout) for the
    chosen variant suffixes (default all six) and list/<name>.txt. Returns the cloud names."""
    vertices, faces = read_mesh(mesh_path)
    if normalize:
        vertices = normalize_mesh(vertices)
    name = name or os.path.splitext(os.path.basename(mesh_path))[0]
    source = mesh_source(vertices, faces)
    # a variant named twice (`--variants clean clean`) is sampled once, in the order first named
    suffixes = list(VARIANTS) if variants is None else list(dict.fromkeys(variants))
    # refused before any cloud is sampled, not once the clouds before it were written
    for suffix in suffixes:
        if suffix not in VARIANTS:
            raise ValueError(f"unknown variant suffix {suffix!r}; choose from {list(VARIANTS)}")
        for field in ("points", "normals", "curv", "pidx"):  # every file write_pcpnet_shape refuses
            path = io.pcpnet_file(out_dir, name + suffix, field)
            if os.path.exists(path) and not overwrite:
                raise FileExistsError(f"{path} already exists; pass --overwrite (overwrite=True) to replace "
                                      "it, or choose another -o or --name")
    names = []
    for suffix in suffixes:
        cloud = name + suffix
        points, normals, pidx = make_cloud(source, suffix, n_points, n_eval, cloud_seed(cloud, salt))
        io.write_pcpnet_shape(out_dir, cloud, points, normals, pidx=pidx, overwrite=overwrite)
        names.append(cloud)
    # the list keeps the variants that earlier calls wrote for this mesh
    list_file = os.path.join(out_dir, "list", name + ".txt")
    earlier = io.read_list(list_file) if os.path.isfile(list_file) else []
    io.write_list(list_file, earlier + [n for n in names if n not in earlier], overwrite=True)
    return names

"""`msecnet orient`, `msecnet reconstruct` and `msecnet render`."""
import sys
import time
import warnings

import numpy as np

from msecnet.io import CLOUD_EXTENSIONS, check_output, read_normals, read_point_cloud, write_point_cloud

from ..utils import positive_int
from .orient import orient_normals


def add_commands(subparsers):
    p = subparsers.add_parser(
        "orient", help="make unoriented normals consistent and outward (MST propagation, Hoppe 1992)",
        description="Orient normals consistently (minimum spanning tree over the kNN graph, one seed per "
                    "connected component at an extreme point, oriented outward), or towards a scanner "
                    "position with --viewpoint. The normals are written at unit length.")
    _cloud_arguments(p)
    p.add_argument("-o", "--output", required=True, help="oriented cloud to write (.ply, .xyz + .normals, .txt, .npy, .npz)")
    p.add_argument("--viewpoint", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="scanner position: turn every normal to face it instead of propagating")
    p.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=run_orient)

    p = subparsers.add_parser(
        "reconstruct", help="Poisson surface reconstruction of an oriented cloud (needs msecnet[recon])",
        description="Screened Poisson reconstruction through Open3D (pip install msecnet[recon]).")
    _cloud_arguments(p, k_help="neighbours per point in the orientation graph of --orient (default 10; "
                               "unused without --orient)")
    p.add_argument("-o", "--output", required=True, help="mesh to write (.ply)")
    p.add_argument("--depth", type=int, default=9, help="octree depth (default 9, as in the MSECNet paper)")
    p.add_argument("--trim", type=float, default=0.0, metavar="Q",
                   help="drop vertices whose density is below this quantile (e.g. 0.05) to cut membranes "
                        "over holes and open borders (default 0: keep all)")
    p.add_argument("--orient", action="store_true", help="orient the normals first (they come unoriented)")
    p.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=run_reconstruct)

    p = subparsers.add_parser(
        "render", help="PNG of a cloud coloured by normal, of its angle error, or of a mesh (needs msecnet[viz])",
        description="Write a PNG: the cloud coloured by normal direction; with --ground-truth, the per-point "
                    "angle error; with --mesh, the shaded mesh.")
    p.add_argument("input", help="cloud with normals, or a mesh with --mesh")
    p.add_argument("--normals", metavar="FILE", help="normals for INPUT (one row per point) if INPUT has none")
    p.add_argument("-o", "--output", required=True, help="PNG to write")
    p.add_argument("--ground-truth", metavar="FILE", help="reference normals: draw the angle error against them")
    p.add_argument("--oriented-error", action="store_true", help="count sign flips as error (default: unoriented)")
    p.add_argument("--max-error", type=float, default=None,
                   help="degrees at the top of the colour scale of --ground-truth (default 60)")
    p.add_argument("--mesh", action="store_true",
                   help="INPUT is a triangle mesh (.ply; other formats are read through Open3D: msecnet[recon])")
    p.add_argument("--up", choices=("x", "y", "z"), default="y", help="axis drawn vertical (default y, as in PCPNet)")
    p.add_argument("--title", help="picture title")
    p.add_argument("--overwrite", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=run_render)


def _cloud_arguments(p, k_help="neighbours per point in the orientation graph (default 10)"):
    p.add_argument("input", help="cloud with normals (PLY with nx ny nz, .xyz with a sibling .normals, ...)")
    p.add_argument("--normals", metavar="FILE",
                   help="normals for INPUT, one row per point, if INPUT has none: a cloud file with normals (as "
                        "INPUT), a .normals or 3-column .txt table, or an (n, 3) .npy array")
    p.add_argument("-k", "--k", type=positive_int, default=10, help=k_help)


def _read_cloud_with_normals(args):
    points, normals = read_point_cloud(args.input)
    if args.normals:
        normals = read_normals(args.normals, len(points))
    if normals is None:
        raise ValueError(f"{args.input} has no normals; pass --normals FILE, or estimate them first "
                         "with `msecnet predict`")
    return points, normals


def _check_output(args, extensions):
    """Refuse a bad output path before any work is done: never an input, even with --overwrite."""
    inputs = [args.input, args.normals, getattr(args, "ground_truth", None)]
    check_output(args.output, inputs, args.overwrite, extensions=extensions)


def run_orient(args):
    _check_output(args, CLOUD_EXTENSIONS)
    points, normals = _read_cloud_with_normals(args)
    start = time.perf_counter()
    oriented = orient_normals(points, normals, k=args.k, viewpoint=args.viewpoint)
    seconds = time.perf_counter() - start
    # unit (tables are read back as normals), in float64: a float32 normal of length 1e-30 squares to 0
    oriented = oriented.astype(np.float64)
    oriented = oriented / np.linalg.norm(oriented, axis=1, keepdims=True)
    write_point_cloud(args.output, points, oriented, overwrite=args.overwrite)
    flipped = int((np.einsum("ij,ij->i", oriented, normals) < 0).sum())
    print(f"oriented {len(points):,} normals in {seconds:.2f} s ({flipped:,} flipped) -> {args.output}")


def run_reconstruct(args):
    from .reconstruct import open3d_module, poisson_reconstruct, write_mesh

    _check_output(args, (".ply",))
    open3d_module()  # fail on a missing extra before any work
    points, normals = _read_cloud_with_normals(args)
    if args.orient:
        normals = orient_normals(points, normals, k=args.k)
    else:
        _warn_if_unoriented(points, normals, args.k)
    start = time.perf_counter()
    vertices, faces, _ = poisson_reconstruct(points, normals, depth=args.depth, trim_quantile=args.trim)
    seconds = time.perf_counter() - start
    write_mesh(args.output, vertices, faces, overwrite=args.overwrite)
    print(f"Poisson depth {args.depth}: {len(vertices):,} vertices, {len(faces):,} triangles in "
          f"{seconds:.1f} s -> {args.output}")


def _warn_if_unoriented(points, normals, k, sample=50_000, seed=0):
    """Poisson given unoriented (or inward) normals writes a broken mesh without a word: compare the
    normals of a sample of the points with the consistent outward orientation of that sample."""
    rows = np.random.default_rng(seed).choice(len(points), min(sample, len(points)), replace=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a sparse sample may fragment the graph; only the share matters
        outward = orient_normals(points[rows], normals[rows], k=k)
    disagree = float(np.mean(np.einsum("ij,ij->i", outward, normals[rows]) < 0))
    if disagree > 0.01:
        what = "point inward" if disagree > 0.9 else "are not consistently oriented"
        print(f"msecnet reconstruct: warning: {disagree:.0%} of the normals disagree with a consistent outward "
              f"orientation, so they {what} and the mesh will be wrong; pass --orient (or run msecnet orient "
              "first)", file=sys.stderr)


def run_render(args):
    from . import render

    error_only = not args.ground_truth
    for option, given, needs in (("--normals", args.mesh and args.normals, "a cloud, not --mesh"),
                                 ("--ground-truth", args.mesh and args.ground_truth, "a cloud, not --mesh"),
                                 ("--oriented-error", error_only and args.oriented_error, "--ground-truth"),
                                 ("--max-error", error_only and args.max_error is not None, "--ground-truth")):
        if given:
            raise ValueError(f"{option} only applies with {needs}")
    _check_output(args, (".png",))
    render.pyplot()  # fail on a missing extra before reading anything
    if args.mesh:
        from .reconstruct import read_mesh

        vertices, faces = read_mesh(args.input)
        render.render_mesh(args.output, vertices, faces, title=args.title, up=args.up)
    else:
        points, normals = _read_cloud_with_normals(args)
        if args.ground_truth:
            reference = read_normals(args.ground_truth, len(points))
            scale = {} if args.max_error is None else {"vmax": args.max_error}  # None: render_error's default
            rmse = render.render_error(args.output, points, normals, reference, oriented=args.oriented_error,
                                       title=args.title, up=args.up, **scale)
            print(f"angle error RMSE {rmse:.2f} degrees")
        else:
            render.render_normals(args.output, points, normals, title=args.title, up=args.up)
    print(f"wrote {args.output}")

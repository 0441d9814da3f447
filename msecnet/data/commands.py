"""`msecnet data download-pcpnet | make-suite | sample`."""
import time

from ..utils import positive_int
from . import pcpnet, suite


def run_download(args):
    names = pcpnet.download_pcpnet(args.dir, url=args.url, zip_path=args.zip, sha256=args.sha256,
                                   keep_zip=not args.delete_zip, timeout=args.timeout)
    lists = sorted(pcpnet.available_lists(args.dir))
    print(f"unpacked {len(names)} files into {args.dir}; lists: {', '.join(lists) or 'none'}")
    return 0


def run_make_suite(args):
    start = time.time()
    manifest = suite.make_suite(args.dir, meshes_dir=args.meshes, cache_dir=args.cache, n_points=args.points,
                                jobs=args.jobs, shapes=args.shapes, overwrite=args.overwrite)
    print(f"PCPNet-like suite in {args.dir}: {len(manifest['clouds'])} clouds "
          f"({manifest['generated_now']} generated now) in {time.time() - start:.1f} s; "
          f"lists: {', '.join(f'{k} ({v})' for k, v in manifest['lists'].items())}")
    return 0


def run_fetch_meshes(args):
    folder = suite.fetch_cgal_meshes(args.cache)
    print(f"suite meshes in {folder}")
    return 0


def run_sample(args):
    variants = None
    if args.variants:
        by_kind = {kind: [s for s, (k, _) in suite.VARIANTS.items() if k == kind] for kind in
                   ("clean", "noise", "gradient", "striped")}
        variants = []
        for v in args.variants:
            if v not in by_kind:
                raise ValueError(f"unknown variant {v!r}; choose from {', '.join(by_kind)}")
            variants += by_kind[v]
    names = suite.sample_user_mesh(args.mesh, args.out, name=args.name, n_points=args.points,
                                   variants=variants, normalize=args.normalize, overwrite=args.overwrite)
    print(f"wrote {len(names)} clouds to {args.out}: {', '.join(names)}")
    return 0


def add_commands(subparsers):
    data = subparsers.add_parser("data", help="datasets: download PCPNet, build the PCPNet-like suite, sample meshes")
    sub = data.add_subparsers(dest="data_command", metavar="DATA_COMMAND", required=True)

    d = sub.add_parser("download-pcpnet", help="fetch and unpack the official PCPNet clouds (pclouds.zip)")
    d.add_argument("dir", help="target folder (clouds at the top, lists in list/)")
    d.add_argument("--url", default=pcpnet.PCPNET_URL, help="where pclouds.zip is served (default: the authors' site)")
    d.add_argument("--zip", default=None, help="unpack an already downloaded pclouds.zip instead")
    d.add_argument("--sha256", default=None, help="expected sha256 of the zip (checked when given)")
    d.add_argument("--timeout", type=float, default=20.0, help="network timeout in seconds (default 20)")
    d.add_argument("--delete-zip", action="store_true", help="delete the downloaded zip after unpacking")
    d.set_defaults(func=run_download)

    m = sub.add_parser(
        "make-suite", help="generate the PCPNet-like suite (CGAL meshes + analytic shapes)",
        description="Generate the PCPNet-like benchmark suite with PCPNet's recipe (it is not PCPNet): "
                    "clouds (100 000 points by default) sampled from Debian's CGAL example meshes (fetched "
                    "with apt-get and cached unless --meshes is given) and analytic shapes, each clean and "
                    "at three noise levels, the test shapes also in two uneven densities, with ground-truth "
                    "normals, evaluation indices (.pidx) and PCPNet's list files. Clouds already present "
                    "are kept, so an interrupted run resumes.")
    m.add_argument("dir", help="output folder")
    m.add_argument("--meshes", default=None,
                   help="folder with the CGAL .off meshes (default: fetched with apt-get and cached)")
    m.add_argument("--cache", default=None, help="cache folder (default $MSECNET_CACHE or ~/.cache/msecnet)")
    m.add_argument("--points", type=positive_int, default=suite.N_POINTS, help="points per cloud (default 100000)")
    m.add_argument("--jobs", type=positive_int, default=None, help="worker processes (default: all cores)")
    m.add_argument("--shapes", nargs="+", default=None, help="generate only these shapes")
    m.add_argument("--overwrite", action="store_true", help="regenerate clouds that already exist (and replace a suite of another size)")
    m.set_defaults(func=run_make_suite)

    f = sub.add_parser("fetch-meshes", help="download and cache the suite's CGAL meshes (needs apt-get)")
    f.add_argument("--cache", default=None, help="cache folder (default $MSECNET_CACHE or ~/.cache/msecnet)")
    f.set_defaults(func=run_fetch_meshes)

    s = sub.add_parser("sample", help="turn a mesh (.off/.obj/.ply) into clouds with the suite's recipe")
    s.add_argument("mesh", help="the triangle mesh to sample (.off, .obj or .ply)")
    s.add_argument("-o", "--out", default=".", help="output folder (PCPNet layout)")
    s.add_argument("--name", default=None, help="cloud name (default: the mesh file's name)")
    s.add_argument("--points", type=positive_int, default=suite.N_POINTS, help="points per cloud (default 100000)")
    s.add_argument("--variants", nargs="+", default=None,
                   help="clean, noise, gradient, striped (default: all six clouds)")
    s.add_argument("--normalize", action="store_true", help="centre and scale to a longest bbox side of 2")
    s.add_argument("--overwrite", action="store_true", help="replace existing clouds of the same name")
    s.set_defaults(func=run_sample)

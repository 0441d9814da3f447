"""`msecnet predict`: normals for one point-cloud file, through the same `predict_normals` path as
`msecnet evaluate`."""
import os
import sys
import time

from .. import io
from ..evaluation import predict_normals
from ..evaluation.commands import add_method_arguments, default_device, model_kwargs
from ..utils import positive_int
from .estimate import PRECISIONS
from .merge import MERGES


def run_predict(args):
    output = args.output or os.path.splitext(args.input)[0] + "_normals.ply"
    io.check_output(output, [args.input], args.overwrite, may_replace_inputs=True)  # before the long estimate
    tuning = {"precision": args.precision, "batch_size": args.batch_size, "merge": args.merge, "seed": args.seed}
    given = {name: value for name, value in tuning.items() if value is not None}  # None: estimate_normals' default
    if args.method != "msecnet" and given:  # before reading a large cloud
        raise ValueError(f"--{next(iter(given)).replace('_', '-')} only applies to --method msecnet")
    options = model_kwargs(args)
    if args.method == "msecnet":
        options.update(given)
    points, _ = io.read_point_cloud(args.input, with_normals=False)
    start = time.perf_counter()
    normals = predict_normals(points, args.method, args.k, default_device(args), **options)
    if args.oriented:
        from ..surface.orient import orient_normals
        normals = orient_normals(points, normals)
    seconds = time.perf_counter() - start
    io.write_point_cloud(output, points, normals, overwrite=args.overwrite)
    print(f"{len(points)} normals ({args.method}, {'oriented' if args.oriented else 'unoriented'}, "
          f"{seconds:.2f} s) written to {output}", file=sys.stderr)
    return 0


def add_commands(subparsers):
    p = subparsers.add_parser(
        "predict", help="estimate the normals of one point-cloud file",
        description="Reads a cloud (.ply, .xyz, .txt, .pts, .npy, .npz), estimates a unit normal for every point and "
                    "writes the points with their normals to OUTPUT, in the format its extension names (.ply and "
                    ".npy/.npz/.txt keep them together; .xyz writes them to a sibling .normals file). MSECNet "
                    "normals are unoriented (a line, not a side) unless --oriented is given. Existing files, the "
                    "input above all, are never replaced without --overwrite.",
        epilog="example: msecnet predict scan.ply -o scan_normals.ply --device cuda --precision bf16")
    p.add_argument("input", metavar="INPUT", help="the point cloud to read")
    p.add_argument("-o", "--output", metavar="OUTPUT", default=None,
                   help="where to write points + normals (default INPUT_normals.ply)")
    add_method_arguments(p)
    p.add_argument("--precision", choices=sorted(PRECISIONS), default=None,
                   help="msecnet compute precision: fp32 (default), tf32, bf16 or fp16 (the last two on CUDA only)")
    p.add_argument("--batch-size", type=positive_int, default=None,
                   help="patches per forward pass (default 128 on CUDA, 16 on the CPU); lower it if the GPU "
                        "runs out of memory")
    p.add_argument("--merge", choices=sorted(MERGES), default=None,
                   help="how a point's predictions from overlapping patches combine: ema (the authors' sign-"
                        "aligned moving average, default) or mean (the paper's sign-aligned mean)")
    p.add_argument("--seed", type=int, default=None, help="seed of the patch cover (default 0); same seed, same result")
    p.add_argument("--oriented", action="store_true",
                   help="make the normals' signs consistent and outward (minimum-spanning-tree propagation)")
    p.add_argument("--overwrite", action="store_true", help="allow replacing OUTPUT, even when it is the input")
    p.set_defaults(func=run_predict)

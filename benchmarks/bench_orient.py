"""Normal orientation (msecnet.surface.orient_normals): speed on 1 000 000 points on the CPU and the
share of signs that agree with the official outward normals of the genuine PCPNet files
armadillo100k and bunny100k, starting from
  (a) the official normals with random sign flips (tests only the propagation),
  (b) PCA normals (k = 16, msecnet.baselines),
  (c) MSECNet predictions, given as --normals NAME=FILE (e.g. armadillo100k=pred/armadillo100k.normals).

    python benchmarks/bench_orient.py [--data ../shared/data/pcpnet] [--points 1000000] [--k 10]

The 1 M-point cloud is an analytic torus knot tube with exact outward normals (no data needed). kNN
time is reported beside scipy's cKDTree on the same points, orientation time without kNN.
"""
import argparse
import os
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from msecnet.baselines import estimate_normals_classical
from msecnet.io import read_pcpnet_shape, read_text_array
from msecnet.ops import knn
from msecnet.surface import orient_normals

HERE = os.path.dirname(os.path.abspath(__file__))
SHAPES = ("armadillo100k", "bunny100k")


def knot_tube(n, seed=0, radius=0.15):
    """Points on a tube around a (2, 3) torus knot, a closed surface that passes close to itself,
    with exact outward normals."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0, 2 * np.pi, n)
    theta = rng.uniform(0, 2 * np.pi, n)
    r = 2 + np.cos(3 * t)
    centre = np.stack([r * np.cos(2 * t), r * np.sin(2 * t), np.sin(3 * t)], 1)
    dr = np.stack([-3 * np.sin(3 * t) * np.cos(2 * t) - 2 * r * np.sin(2 * t),
                   -3 * np.sin(3 * t) * np.sin(2 * t) + 2 * r * np.cos(2 * t), 3 * np.cos(3 * t)], 1)
    tangent = dr / np.linalg.norm(dr, axis=1, keepdims=True)
    side = np.cross(tangent, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    other = np.cross(tangent, side)
    normals = np.cos(theta)[:, None] * side + np.sin(theta)[:, None] * other
    return centre + radius * normals, normals


def agreement(oriented, truth):
    return float(np.mean(np.einsum("ij,ij->i", oriented, truth) > 0))


def timed(fn):
    start = time.perf_counter()
    result = fn()
    return result, time.perf_counter() - start


def bench_million(num_points, k, seed):
    points, truth = knot_tube(num_points, seed)
    flipped = truth * np.random.default_rng(seed + 1).choice([-1.0, 1.0], num_points)[:, None]
    query = torch.from_numpy(points.astype(np.float32))
    offsets = torch.tensor([num_points], dtype=torch.int32)
    (idx, _), t_ours = timed(lambda: knn(query, offsets, query, offsets, k + 1))
    (_, scipy_idx), t_scipy = timed(lambda: cKDTree(points.astype(np.float32)).query(points.astype(np.float32), k + 1,
                                                                                       workers=-1))
    same = float(np.mean(np.sort(idx.numpy(), 1) == np.sort(scipy_idx, 1)))  # the same work, or the times mean nothing
    oriented, t_orient = timed(lambda: orient_normals(points, flipped, neighbors=idx.numpy()))
    _, t_total = timed(lambda: orient_normals(points, flipped, k=k))
    print(f"{num_points:,} points, k = {k}, {torch.get_num_threads()} threads")
    print(f"  kNN msecnet.ops.knn {t_ours:6.2f} s | scipy cKDTree {t_scipy:6.2f} s | scipy/ours {t_scipy / t_ours:.2f}x "
          f"| same neighbours {same:.4%}")
    print(f"  orientation without kNN {t_orient:6.2f} s; orient_normals end to end {t_total:6.2f} s")
    print(f"  agreement with the exact outward normals: {agreement(oriented, truth):.4%}")


def bench_shapes(data, k, predictions, seed):
    print(f"agreement with the official outward normals (genuine PCPNet files), k = {k}")
    for name in SHAPES:
        try:
            shape = read_pcpnet_shape(data, name, use_cache=False, fields=("normals",))
        except FileNotFoundError as exc:  # a folder with only some of the shapes still scores those
            print(f"  {name}: skipped ({exc})")
            continue
        points, truth = shape.points.astype(np.float64), shape.normals.astype(np.float64)
        starts = {
            "official + random flips": truth * np.random.default_rng(seed).choice([-1.0, 1.0], len(truth))[:, None],
            "PCA k=16": estimate_normals_classical(points, "pca", 16).numpy(),
        }
        if name in predictions:
            starts["MSECNet " + os.path.basename(predictions[name])] = read_text_array(predictions[name], ncols=3)
        for label, start in starts.items():
            oriented, seconds = timed(lambda: orient_normals(points, start, k=k))
            print(f"  {name:14s} from {label:28s} {agreement(oriented, truth):8.4%}  ({seconds:.2f} s)")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.path.join(HERE, "..", "..", "shared", "data", "pcpnet"),
                        help="folder with armadillo100k and bunny100k (.xyz, .normals)")
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--normals", action="append", default=[], metavar="NAME=FILE",
                        help="MSECNet predictions for a shape, e.g. bunny100k=out/bunny100k.normals")
    args = parser.parse_args()
    predictions = dict(item.split("=", 1) for item in args.normals)
    unknown = set(predictions) - set(SHAPES)
    if unknown:
        parser.error(f"--normals names unknown shapes {sorted(unknown)}; use {', '.join(SHAPES)}")
    bench_million(args.points, args.k, args.seed)
    if os.path.isdir(args.data):
        bench_shapes(args.data, args.k, predictions, args.seed)
    else:
        print(f"{args.data} not found: skipped the armadillo100k / bunny100k agreement")


if __name__ == "__main__":
    main()

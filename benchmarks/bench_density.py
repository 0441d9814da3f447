"""Accuracy against point density: the genuine PCPNet clouds with ground truth (armadillo100k,
bunny100k), randomly subsampled, with the shipped MSECNet and with PCA at k = 16 and 30. The
shipped models were trained on 100 000-point clouds: this shows how far below that they hold up.
Prints a markdown table (unoriented RMSE in degrees over every kept point), writes JSON and, with
--plot, a picture of RMSE against points.

    python benchmarks/bench_density.py [--pcpnet ../shared/data/pcpnet] [--points 3000 ... 100000]
        [--device cpu] [--seed 0] [--json FILE] [--plot FILE.png]
"""
import argparse
import json
import os
import time

import numpy as np
import torch

import msecnet
from msecnet import io
from msecnet.baselines import estimate_normals_classical
from msecnet.evaluation.metrics import angle_errors, rmse
from msecnet.utils import pyplot

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_PCPNET = os.path.join(HERE, "..", "..", "shared", "data", "pcpnet")
CLOUDS = ("armadillo100k", "bunny100k")
PCA_K = (16, 30)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pcpnet", default=DEFAULT_PCPNET, help="folder with the genuine .xyz and .normals files")
    parser.add_argument("--points", type=int, nargs="+", default=[3000, 10000, 30000, 100000])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--seed", type=int, default=0, help="of the subsampling")
    parser.add_argument("--json", default=os.path.join(HERE, "results", "bench_density.json"))
    parser.add_argument("--plot", metavar="FILE", help="write RMSE against points as a PNG (needs matplotlib)")
    args = parser.parse_args()
    model = msecnet.load_pretrained(device=args.device)
    rows = []
    print(f"| cloud | points | MSECNet | {' | '.join(f'PCA k={k}' for k in PCA_K)} | MSECNet s |")
    print("|---|---|---|" + "---|" * len(PCA_K) + "---|")
    for name in CLOUDS:
        points, truth = io.read_point_cloud(os.path.join(args.pcpnet, name + ".xyz"))
        for count in args.points:
            keep = np.random.default_rng([args.seed, count]).choice(len(points), count, replace=False)
            cloud, gt = points[keep], truth[keep]
            start = time.perf_counter()
            ours = msecnet.estimate_normals(cloud, model=model, device=args.device)
            seconds = time.perf_counter() - start
            row = {"cloud": name, "points": count, "msecnet": rmse(angle_errors(ours, gt)), "seconds": round(seconds, 2)}
            for k in PCA_K:
                row[f"pca_k{k}"] = rmse(angle_errors(estimate_normals_classical(cloud, "pca", k=k).cpu().numpy(), gt))
            rows.append(row)
            pca = " | ".join(f"{row[f'pca_k{k}']:.2f}" for k in PCA_K)
            print(f"| {name} | {count:,} | {row['msecnet']:.2f} | {pca} | {seconds:.1f} |", flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump({"device": args.device, "seed": args.seed, "rows": rows}, f, indent=1)
    if args.plot:
        plot(args.plot, rows)


def plot(path, rows):
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, colour in zip(CLOUDS, ("tab:blue", "tab:orange")):
        mine = [r for r in rows if r["cloud"] == name]
        counts = [r["points"] for r in mine]
        ax.plot(counts, [r["msecnet"] for r in mine], "o-", color=colour, label=f"{name} MSECNet")
        ax.plot(counts, [r[f"pca_k{PCA_K[0]}"] for r in mine], "s--", color=colour, label=f"{name} PCA k={PCA_K[0]}")
    ax.set_xscale("log")
    ax.set_xlabel("points in the cloud (random subsample)")
    ax.set_ylabel("RMSE (degrees)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Genuine PCPNet clouds, subsampled: shipped MSECNet against PCA")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()

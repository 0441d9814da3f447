"""PCA and jet normals (msecnet.baselines, on msecnet.ops.knn) over the six test lists of the
PCPNet-like suite, and on the genuine armadillo100k, for k = 16 .. 256, with the time each run took.
Writes a markdown table and the full JSON; the lead pastes the table into benchmarks/RESULTS.md.

    python benchmarks/bench_baselines.py --suite SUITE_DIR [--pcpnet ../shared/data/pcpnet]
        [--k 16 32 64 128 256] [--methods pca jet] [--device cuda] [--scope full|eval] [--out DIR]

--scope full (default) estimates every point of every cloud (the time a user waits), eval only the
5 000 evaluation points (same scores, for slow machines). The suite is generated with
`msecnet data make-suite SUITE_DIR`.
"""
import argparse
import json
import os
import platform
import sys
import time

import torch

from msecnet import io, ops
from msecnet.evaluation import PROTOCOL_LISTS, evaluate, report

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_PCPNET = os.path.join(HERE, "..", "..", "shared", "data", "pcpnet")


def run(data_dir, lists, method, k, device, full_cloud):
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    results, _ = evaluate(data_dir, lists, method, k, device, show_progress=False, full_cloud=full_cloud)
    results["wall_seconds"] = round(time.perf_counter() - start, 2)
    return results


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", required=True, help="the PCPNet-like suite folder")
    parser.add_argument("--pcpnet", default=DEFAULT_PCPNET, help="genuine PCPNet folder (armadillo100k row)")
    parser.add_argument("--k", type=int, nargs="+", default=[16, 32, 64, 128, 256])
    parser.add_argument("--methods", nargs="+", default=["pca", "jet"], choices=["pca", "jet"])
    parser.add_argument("--lists", nargs="+", default=list(PROTOCOL_LISTS), help="suite lists to run")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--scope", choices=["full", "eval"], default="full")
    parser.add_argument("--out", default=os.path.join(HERE, "out"))
    args = parser.parse_args()
    full = args.scope == "full"
    suite_runs, genuine_runs = [], []
    arm_list = None
    if os.path.isfile(os.path.join(args.pcpnet, "armadillo100k.pidx")):
        arm_list = os.path.join(args.out, "armadillo100k_list.txt")
        io.write_list(arm_list, ["armadillo100k"], overwrite=True)
    for method in args.methods:
        for k in args.k:
            r = run(args.suite, args.lists, method, k, args.device, full)
            suite_runs.append(r)
            print(f"suite {method} k={k}: average {r['average']} in {r['wall_seconds']} s", flush=True)
            if arm_list:
                g = run(args.pcpnet, [arm_list], method, k, args.device, full)
                genuine_runs.append(g)
                print(f"armadillo100k {method} k={k}: {g['shapes']['armadillo100k']['rmse']:.2f}", flush=True)
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    head = (f"PCA / jet normals (msecnet.baselines, ops backend {ops.get_backend()}) on {args.device} "
            f"({device_name}, {torch.get_num_threads()} CPU threads); times = {suite_runs[0]['timed']}, "
            "whole run incl. file reading.")
    md = ["## Classical baselines on the PCPNet-like suite (angle RMSE, degrees)", "", head,
          report.table_markdown(suite_runs).rstrip("\n"), "", "| Run | wall s |", "|---|---|"]
    md += [f"| {report.row_label(r)} | {r['wall_seconds']:.1f} |" for r in suite_runs]
    if genuine_runs:
        md += ["", "## Genuine PCPNet armadillo100k (training shape, 5 000 .pidx points)", "",
               "| Method | RMSE | PGP(10) | s |", "|---|---|---|---|"]
        md += [f"| {report.row_label(g)} | {g['shapes']['armadillo100k']['rmse']:.2f} | "
               f"{g['shapes']['armadillo100k']['pgp'][10]:.3f} | {g['shapes']['armadillo100k']['seconds']:.2f} |"
               for g in genuine_runs]
    text = "\n".join(md) + "\n"
    os.makedirs(args.out, exist_ok=True)
    io.atomic_write(os.path.join(args.out, "baselines.md"), lambda f: f.write(text.encode()), overwrite=True)
    payload = json.dumps({"argv": sys.argv, "suite": suite_runs, "genuine": genuine_runs}, indent=1)
    io.atomic_write(os.path.join(args.out, "baselines.json"), lambda f: f.write(payload.encode()), overwrite=True)
    print(text)


if __name__ == "__main__":
    main()

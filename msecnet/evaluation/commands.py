"""`msecnet evaluate` (the field's protocol, Table 1 + pictures), and the method options that
`msecnet predict` (msecnet.inference.commands) shares; both go through `predict_normals`."""
import os

from .. import io
from ..utils import device_name, positive_int
from . import METHODS, evaluate


def add_method_arguments(parser):
    """--method / --k / --device / --weights, shared by evaluate and predict."""
    parser.add_argument("--method", choices=METHODS, default="msecnet",
                        help="msecnet (the network), pca or jet (classical, through our kNN)")
    parser.add_argument("--k", type=positive_int, default=None,
                        help="neighbours for pca/jet (default 16; the literature uses 18/112/450)")
    parser.add_argument("--device", type=device_name, default=None, help="cpu, cuda, cuda:1 ... (default: CUDA when available)")
    parser.add_argument("--weights", default=None, help="msecnet weights: a file or a shipped model name (default: the best shipped one)")


def model_kwargs(args):
    if args.method != "msecnet":
        if args.weights:
            raise ValueError("--weights only applies to --method msecnet")
        return {}
    if args.k is not None:
        raise ValueError("--k only applies to --method pca|jet")
    if not args.weights:
        return {}
    from ..pretrained import load_pretrained, load_weights
    if os.path.isfile(args.weights):
        return {"model": load_weights(args.weights)}
    if os.path.isdir(args.weights):
        raise ValueError(f"--weights {args.weights} is a folder; give a weights file (`msecnet export-weights "
                         f"{args.weights} -o model.pt` writes one from a training run)")
    return {"model": load_pretrained(args.weights)}


def default_device(args):
    if args.device:
        return args.device
    import torch
    return "cuda" if torch.cuda.is_available() else "cpu"


def run_evaluate(args):
    from . import report
    if os.path.isfile(args.data_dir):
        raise ValueError(f"{args.data_dir} is a file; evaluate takes a folder of clouds (`msecnet predict` "
                         "takes one file)")
    if not os.path.isdir(args.data_dir):
        raise FileNotFoundError(f"{args.data_dir}: no such data folder")
    k = args.k
    if args.method in ("pca", "jet") and k is None:
        from ..baselines import DEFAULT_K
        k = DEFAULT_K[args.method]
    if args.resume and not args.out:
        raise ValueError("--resume needs --out: the folder where the interrupted run kept its scores")
    if args.json and os.path.splitext(args.json)[1].lower() != ".json":  # it replaces what it names
        raise ValueError(f"--json {args.json}: name the results file *.json (it and its _errors.npz are replaced)")
    # checked now, not when they are written: after every cloud was scored, or after the first one
    if args.json and os.path.isdir(args.json):
        raise ValueError(f"--json {args.json} is a folder; name the results file, e.g. {args.json}/results.json")
    if args.out and os.path.exists(args.out) and not os.path.isdir(args.out):
        raise ValueError(f"--out {args.out} is a file; name a folder for the report (it is created if missing)")
    for path in ([args.json] if args.json else []) + ([os.path.join(args.out, "report.md")] if args.out else []):
        io.check_can_write(path)
    done_dir = os.path.join(args.out, "clouds") if args.out else None  # each cloud's score, as it is done
    results, per_point = evaluate(args.data_dir, args.list, args.method, k, default_device(args),
                                  done_dir=done_dir, reuse=args.resume, **model_kwargs(args))
    if not results["shapes"]:  # say why: a list of misspelt or absent clouds is not one without ground truth
        skipped = {c: why for e in results["lists"].values() for c, why in e["skipped"].items()}
        reasons = "; ".join(f"{c}: {why}" for c, why in list(skipped.items())[:3])
        reasons += "; ..." if len(skipped) > 3 else ""
        raise RuntimeError(f"none of the listed clouds could be scored ({reasons})")
    print(report.table_markdown([results], seconds=True))
    print(report.pgp_markdown(results))
    skipped = sum(len(e["skipped"]) for e in results["lists"].values())
    if skipped:
        print(f"({skipped} listed clouds skipped: missing, unreadable, without ground truth or too small; "
              "see the report)")
    if args.json:
        report.write_json(args.json, results)
        report.write_errors(os.path.splitext(args.json)[0] + "_errors.npz", per_point)
    if args.out:
        report.write_report(args.out, results, per_point, figures=not args.no_figures)
        print(f"report, per-point errors{'' if args.no_figures else ', PGP curves and renders'} in {args.out}")
    return 0


def add_commands(subparsers):
    e = subparsers.add_parser(
        "evaluate", help="score normals with the field's protocol (angle RMSE, PGP) and draw the figures",
        description="Scores every listed cloud that has ground truth: per-shape angle RMSE on the evaluation "
                    "indices, the mean per list, the average of the six test lists, PGP(5..30). Works on the "
                    "real PCPNet layout, the PCPNet-like suite and a folder of clouds with normals.")
    e.add_argument("data_dir", help="folder of clouds (PCPNet layout, lists in list/ or beside the clouds)")
    e.add_argument("--list", nargs="+", default=None,
                   help="list names or files (default: the six test lists that exist, else every cloud)")
    add_method_arguments(e)
    e.add_argument("--json", default=None, help="write the results as JSON (per-point errors beside it)")
    e.add_argument("--out", default=None, help="folder for report.md, results.json, errors.npz and PNG figures")
    e.add_argument("--no-figures", action="store_true", help="skip the PGP curves and error renders")
    e.add_argument("--resume", action="store_true",
                   help="reuse the scores an earlier run with the same --out, method, settings, weights and "
                        "cloud files kept in OUT/clouds/ (each cloud is kept there as it is done)")
    e.set_defaults(func=run_evaluate)

"""`msecnet train` and `msecnet export-weights`."""
import argparse
import dataclasses
import json
import os

from ..io import check_output
from ..model import MSECNetConfig
from ..utils import device_name
from . import checkpoint as ckpt
from .dataset import TRAIN_LIST, VAL_LIST
from .trainer import PRECISIONS, TrainConfig, train

# CLI option -> TrainConfig field, for the options that may be given (all default to "not given", so
# a resumed run keeps what its checkpoint recorded unless told otherwise).
_OPTIONS = {
    "epochs": "epochs", "batch_size": "batch_size", "d_fused": "d_fused", "patch_size": "patch_size",
    "precision": "precision", "device": "device", "train_list": "train_list", "val_list": "val_list",
    "val_patches": "val_patches", "centers_per_epoch": "centers_per_epoch", "max_steps": "max_steps",
    "time_limit": "time_limit", "checkpoint_minutes": "checkpoint_minutes", "sync_bn": "sync_bn",
    "backend": "backend", "compile": "compile", "seed": "seed", "log_every": "log_every",
}


def add_commands(subparsers):
    p = subparsers.add_parser(
        "train", help="train MSECNet on a PCPNet-layout data directory",
        description="Train MSECNet with the authors' protocol (AdamW 2e-3, cosine to 2e-5 over 150 epochs, batch "
                    "128, 32 000 patch centres per epoch). Writes RUN_DIR/log.jsonl and exact-resume checkpoints "
                    "RUN_DIR/checkpoints/{last,best} (shards of at most 16 MB). Under torchrun the global batch is "
                    "split over the processes.")
    p.add_argument("data_dir", metavar="DATA_DIR", help="folder of .xyz/.normals clouds and list files")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder (logs, checkpoints)")
    p.add_argument("--resume", action="store_true", help="continue the run in RUN_DIR exactly where it stopped")
    p.add_argument("--epochs", type=int, help="planned epochs (default 150)")
    p.add_argument("--batch-size", type=int, help="global batch of patches (default 128)")
    p.add_argument("--d-fused", type=int, help="MSEC stream width: 256, 512 (default) or 1024")
    p.add_argument("--patch-size", type=int, help="points per patch (default 700)")
    p.add_argument("--precision", choices=PRECISIONS, help="fp32 (default), tf32 matmuls, or bf16 autocast")
    p.add_argument("--device", type=device_name, help="cpu, cuda or cuda:N (default: cuda when available)")
    p.add_argument("--train-list", help=f"list of training clouds (default {TRAIN_LIST})")
    p.add_argument("--val-list", help=f"list of held-out validation clouds of the training shapes (default "
                                      f"{VAL_LIST} when present; '' for none)")
    p.add_argument("--val-patches", type=int, help="fixed validation patches (default 2048)")
    p.add_argument("--centers-per-epoch", type=int, help="patch centres per epoch (default 32000)")
    p.add_argument("--max-steps", type=int, help="stop (with a checkpoint) once the run has made this many steps")
    p.add_argument("--time-limit", type=float, metavar="MINUTES", help="stop (with a checkpoint) after this long")
    p.add_argument("--checkpoint-minutes", type=float, help="minutes between checkpoints (default 5)")
    p.add_argument("--sync-bn", action="store_true", default=None, help="SyncBatchNorm across GPUs under DDP")
    p.add_argument("--backend", choices=("native", "reference"), help="point ops: our kernels (default) or the "
                                                                      "pure-PyTorch references")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                   help="torch.compile the model for the training steps (the first step compiles, a minute or "
                        "so; default: on CUDA, falling back to eager if compiling fails); a resumed run keeps its "
                        "setting unless given")
    p.add_argument("--seed", type=int, help="seed of the centres, the initial weights and dropout (default 0)")
    p.add_argument("--log-every", type=int, help="steps between log lines (default 25)")
    p.add_argument("--model-option", action="append", metavar="KEY=VALUE",
                   help="an MSECNetConfig field for ablations, repeatable (e.g. msec_stream=false for the "
                        "backbone-only model, backbone=dgcnn, num_scales=2); a resumed run keeps its own")
    p.set_defaults(func=_train)

    e = subparsers.add_parser(
        "export-weights", help="turn a training run into a weights file with a model card",
        description="Write the run's best checkpoint (else its last) as a msecnet weights file (.pt, at most "
                    "16 MB) and its model card (.json beside it).")
    e.add_argument("run_dir", metavar="RUN_DIR", help="the --out folder of `msecnet train`, or one checkpoint folder")
    e.add_argument("-o", "--output", required=True, metavar="FILE", help="weights file to write (.pt)")
    e.add_argument("--description", help="what the training data was, for the model card (e.g. "
                                          "'PCPNet-like suite, trainingset_whitenoise')")
    e.add_argument("--overwrite", action="store_true", help="replace FILE if it exists")
    e.set_defaults(func=_export)


def _train(args):
    given = {field: getattr(args, opt) for opt, field in _OPTIONS.items() if getattr(args, opt) is not None}
    base = {}
    if args.resume:
        base = dict(ckpt.read_index(os.path.join(args.out, "checkpoints", "last"))["meta"]["train_config"])
        # budget options belong to one invocation: never inherit them from the checkpoint
        base.update(max_steps=None, time_limit=None)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    if args.model_option:
        given["model_options"] = dict(base.get("model_options", {}), **parse_model_options(args.model_option))
    config = TrainConfig(**{k: v for k, v in base.items() if k in fields} | given | {"data_dir": args.data_dir,
                                                                                    "out": args.out})
    summary = train(config, resume=args.resume)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({k: summary[k] for k in ("reason", "step", "epoch", "total_steps", "train_loss",
                                                  "val_loss", "val_rmse_deg")}))
    return 130 if summary["reason"] == "interrupted" else 0  # a signal's stop, checkpoint saved: the shell's code


def parse_model_options(items):
    """["msec_stream=false", "num_scales=2"] -> {"msec_stream": False, "num_scales": 2}, typed by MSECNetConfig."""
    types = {f.name: type(f.default) for f in dataclasses.fields(MSECNetConfig) if f.name != "d_fused"}
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            raise ValueError(f"--model-option {item!r}: expected KEY=VALUE with KEY one of {sorted(types)} "
                             f"(d_fused has its own option --d-fused)")
        kind = types[key]
        if kind is bool:
            if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(f"--model-option {item!r}: {key} takes true or false")
            options[key] = value.lower() in ("true", "1", "yes")
        else:
            try:
                options[key] = kind(value)
            except ValueError:
                raise ValueError(f"--model-option {item!r}: {key} takes a {kind.__name__}") from None
    MSECNetConfig(**options)  # refuse an invalid combination now, not after the data has loaded
    return options


def _export(args):
    card_path = os.path.splitext(args.output)[0] + ".json"  # where save_weights writes the model card
    if card_path == args.output:
        raise ValueError(f"-o {args.output}: -o names the weights file (.pt); its model card is written beside "
                         "it as .json")
    for path in (args.output, card_path):  # before the checkpoint loads: folders, unwritable places, old files
        check_output(path, [], args.overwrite, extensions=None)
    card = {"description": args.description} if args.description else {}
    written = ckpt.export_weights(args.run_dir, args.output, card)
    print(json.dumps(written, indent=2))
    return 0

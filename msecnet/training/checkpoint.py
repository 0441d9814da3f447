"""Exact-resume training checkpoints, split into shards of at most 16 MB so a run can be carried
between machines, and the export of a finished run to the shipped-weights format.

A checkpoint is a directory (`RUN_DIR/checkpoints/last`, `.../best`) holding `index.json` and the
shards it names. The whole state is serialised once with torch.save and the bytes are cut into
shards; every write goes to a fresh name first and the index is replaced last (os.replace), so a run
killed mid-write leaves the previous checkpoint intact. Shards the new index no longer names are
removed afterwards."""
import functools
import hashlib
import io
import json
import os
import random
import subprocess
import uuid

import numpy as np
import torch

FORMAT = "msecnet-train-checkpoint-v1"
MAX_SHARD_BYTES = 16 * 1024 * 1024
INDEX = "index.json"


def _write_atomic(path, data):
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_checkpoint(directory, state, max_shard_bytes=MAX_SHARD_BYTES, meta=None):
    """Write `state` (a dict of tensors, numbers, strings, lists) as a sharded checkpoint; `meta` (plain
    JSON) is stored in the index, readable without loading the state."""
    if max_shard_bytes <= 0:
        raise ValueError(f"max_shard_bytes must be positive, got {max_shard_bytes}")
    os.makedirs(directory, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(dict(state, format=FORMAT), buffer)
    blob = buffer.getbuffer()
    token = uuid.uuid4().hex[:12]
    shards = []
    for i, start in enumerate(range(0, max(len(blob), 1), max_shard_bytes)):
        piece = bytes(blob[start:start + max_shard_bytes])
        name = f"shard-{token}-{i:04d}.bin"
        _write_atomic(os.path.join(directory, name), piece)
        shards.append({"file": name, "bytes": len(piece), "sha256": hashlib.sha256(piece).hexdigest()})
    index = {"format": FORMAT, "total_bytes": len(blob), "shards": shards,
             "epoch": state.get("epoch"), "step": state.get("step"), "meta": meta or {}}
    _write_atomic(os.path.join(directory, INDEX), json.dumps(index, indent=1).encode())
    keep = {s["file"] for s in shards} | {INDEX}
    for name in os.listdir(directory):
        if name not in keep and name.startswith("shard-"):
            os.remove(os.path.join(directory, name))
    return index


def checkpoint_exists(directory):
    return os.path.isfile(os.path.join(directory, INDEX))


def read_index(directory):
    path = os.path.join(directory, INDEX)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no checkpoint in {directory} (its {INDEX} is missing)")
    with open(path) as f:
        try:
            index = json.load(f)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} is damaged ({exc}); the checkpoint cannot be read, resume from another "
                             "one or start a new run") from None
    if not isinstance(index, dict) or index.get("format") != FORMAT:
        raise ValueError(f"{path} is not an msecnet training checkpoint ({FORMAT})")
    return index


def shard_files(directory):
    """Paths of the shards the checkpoint's index names."""
    return [os.path.join(directory, s["file"]) for s in read_index(directory)["shards"]]


def load_checkpoint(directory, map_location="cpu"):
    """Read a sharded checkpoint back, checking every shard against the index."""
    index = read_index(directory)
    parts = []
    for shard in index["shards"]:
        shard_path = os.path.join(directory, shard["file"])
        if not os.path.isfile(shard_path):
            raise FileNotFoundError(f"checkpoint shard {shard_path} is missing: copy the whole directory {directory}")
        with open(shard_path, "rb") as f:
            data = f.read()
        if len(data) != shard["bytes"] or hashlib.sha256(data).hexdigest() != shard["sha256"]:
            raise RuntimeError(f"checkpoint shard {shard_path} is corrupt or truncated: copy it again")
        parts.append(data)
    return torch.load(io.BytesIO(b"".join(parts)), map_location=map_location, weights_only=True)


def capture_rng_state():
    """Every random stream the training loop touches, in a form torch.load(weights_only) accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos,
                                                       has_gauss, cached],
             "python": list(random.getstate()), "cuda": None}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state()  # this process's GPU only (one GPU per DDP rank)
    return state


def restore_rng_state(state):
    torch.set_rng_state(state["torch"])
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    if state["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])


@functools.lru_cache(maxsize=1)
def git_commit():
    """The source commit: the MSECNET_COMMIT environment variable when set (a tree copied to a GPU
    machine, whose own git state, if any, is stale), else git's HEAD with '+dirty' for local changes,
    else None."""
    if os.environ.get("MSECNET_COMMIT"):
        return os.environ["MSECNET_COMMIT"]
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "") if commit else None


def resolve_checkpoint(path):
    """A checkpoint directory itself, or a run directory (its best checkpoint, else its last)."""
    if checkpoint_exists(path):
        return path
    for which in ("best", "last"):
        candidate = os.path.join(path, "checkpoints", which)
        if checkpoint_exists(candidate):
            return candidate
    raise FileNotFoundError(f"{path} holds no training checkpoint (neither {INDEX} nor checkpoints/best or "
                            "checkpoints/last); pass the RUN_DIR given to `msecnet train --out`")


def export_weights(checkpoint_dir, out_path, card=None):
    """Turn a training checkpoint into a shipped-weights file (msecnet.pretrained.save_weights) with a
    model card recording the data, protocol, epochs done of planned, commit and final losses; `card`
    entries override or extend those. Returns the card as written."""
    from ..model import MSECNet, MSECNetConfig
    from ..pretrained import save_weights

    directory = resolve_checkpoint(checkpoint_dir)
    state = load_checkpoint(directory)
    model = MSECNet.from_config(MSECNetConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
    cfg = state["train_config"]
    history = state["history"]
    written = {
        "name": os.path.splitext(os.path.basename(out_path))[0],
        "model": {"d_fused": state["model_config"].get("d_fused"),
                  "parameters": sum(p.numel() for p in model.parameters() if p.requires_grad)},
        "data": {"dir": os.path.abspath(cfg["data_dir"]), "train_list": cfg["train_list"],
                 "train_clouds": state["data"]["train_clouds"], "val_list": state["data"].get("val_list", cfg["val_list"]),
                 "val_clouds": state["data"]["val_clouds"]},
        "protocol": {k: cfg[k] for k in ("epochs", "batch_size", "centers_per_epoch", "patch_size", "lr",
                                         "lr_min", "weight_decay", "precision", "seed")}
                    | {"optimizer": "AdamW", "schedule": "cosine annealing per epoch",
                       "world_size": state.get("world_size", 1)},
        "epochs_done": state["epoch"], "epochs_planned": cfg["epochs"], "steps": state["step"],
        "checkpoint": os.path.basename(os.path.normpath(directory)),
        "commit": state.get("commit"),  # the training's; None where it ran outside a git checkout
        "final_train_loss": history.get("train_loss"),
        "final_val_loss": history.get("val_loss"), "final_val_rmse_deg": history.get("val_rmse_deg"),
        "best_val_loss": history.get("best_val_loss"), "best_epoch": history.get("best_epoch"),
    }
    written.update(card or {})
    out_dir = os.path.dirname(os.path.abspath(out_path))
    os.makedirs(out_dir, exist_ok=True)
    return save_weights(model, out_path, written)

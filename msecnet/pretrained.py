"""Shipped weights: `msecnet/weights/<name>.pt` (config + state dict, at most 16 MB, float16 where
needed to fit) beside `<name>.json`, the model card (data, protocol, epochs, commit, losses, sha256
of the .pt). `save_weights` writes both; `load_pretrained` checks the hash and builds the model."""
import io
import json
import os

import torch

from .io import atomic_write, write_text
from .utils import file_sha256

WEIGHTS_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "weights")
FORMAT = "msecnet-weights-v1"
MAX_BYTES = 16 * 1024 * 1024
DEFAULT_NAME = "msecnet-d512-suite"


def available():
    """Names of the weights shipped with this installation."""
    if not os.path.isdir(WEIGHTS_DIR):
        return []
    return sorted(f[:-5] for f in os.listdir(WEIGHTS_DIR) if f.endswith(".json"))


def save_weights(model, path, card=None, half=None):
    """Write `path` (.pt) and its model card (.json beside it; `card`: entries of your own, a dict).
    `half=None` stores float16 only when float32 would exceed 16 MB. Replaces both files."""
    path = os.fspath(path)
    if card is not None and not isinstance(card, dict):  # checked before the .pt is written
        raise TypeError(f"card must be a dict of model-card entries (or None), got {type(card).__name__}")
    # float32 whatever the model's dtype (float64, bfloat16): the card's dtype and the size test count on it
    state = {k: v.detach().cpu().float() if v.is_floating_point() else v.detach().cpu()
             for k, v in model.state_dict().items()}
    fp32_bytes = sum(v.numel() * v.element_size() for v in state.values())
    if half is None:
        half = fp32_bytes > MAX_BYTES * 0.98
    if half:
        state = {k: v.half() if v.is_floating_point() else v for k, v in state.items()}
    buffer = io.BytesIO()  # at most 16 MB: sized in memory, so nothing is left behind when it is too big
    torch.save({"format": FORMAT, "config": model.config.to_dict(), "state_dict": state}, buffer)
    if buffer.tell() > MAX_BYTES:
        raise ValueError(f"{path}: weights would take more than 16 MB even in float16")
    atomic_write(path, lambda f: f.write(buffer.getbuffer()), overwrite=True)
    card = dict(card or {}, file=os.path.basename(path), sha256=file_sha256(path), dtype="float16" if half else "float32")
    write_text(os.path.splitext(path)[0] + ".json", json.dumps(card, indent=2), overwrite=True)
    return card


def load_weights(path, device="cpu"):
    """Build the model stored in a weights file (checking the sha256 of its card when present)."""
    from .inference.estimate import _resolve_device
    from .model import MSECNet, MSECNetConfig

    if device is not None:  # a missing GPU said plainly, not as torch's AssertionError after the load
        device = _resolve_device(device, None, None)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no weights file at {path}")
    card_path = os.path.splitext(path)[0] + ".json"
    card = {}
    if os.path.isfile(card_path):
        try:
            with open(card_path) as f:
                card = json.load(f)
        except ValueError:  # not JSON (a notes file, a card cut short)
            card = None
        if not isinstance(card, dict):
            raise ValueError(f"{card_path} (read as the card beside the weights) is not the model card of {path} "
                             "(a JSON object); move it away or export the weights again")
        if card.get("sha256") and card["sha256"] != file_sha256(path):
            if os.path.realpath(os.path.dirname(path)) == os.path.realpath(WEIGHTS_DIR):
                raise RuntimeError(f"{path} does not match the sha256 in {card_path}: the file is corrupt; reinstall msecnet")
            raise RuntimeError(f"{path} does not match the sha256 in {card_path}: the file is corrupt or was replaced "
                               f"without its card; export the weights again, or remove {card_path} to load them unchecked")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # EOFError, UnpicklingError, zip errors: torch's texts suggest unsafe loading
        raise ValueError(f"{path} is not a readable msecnet weights file ({type(e).__name__}); give a file "
                         "written by `msecnet export-weights` or a shipped name") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT or not {"config", "state_dict"} <= blob.keys():
        raise ValueError(f"{path} is not an msecnet weights file ({FORMAT})")
    model = MSECNet.from_config(MSECNetConfig.from_dict(blob["config"]))
    try:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()})
    except RuntimeError as e:  # missing, unexpected or mis-shaped tensors: torch's text names them
        raise ValueError(f"{path}: its weights do not fit the model of its config ({e}); give a file written by "
                         "`msecnet export-weights`") from None
    model.card = card
    return model.eval().to(device)


def _shipped_path(name):
    names = available()
    name = name or (DEFAULT_NAME if DEFAULT_NAME in names else (names[0] if names else DEFAULT_NAME))
    if name not in names:
        raise ValueError(f"no shipped weights named {name!r}; available: {names or 'none'}")
    return os.path.join(WEIGHTS_DIR, name + ".pt")


def load_pretrained(name=None, device="cpu"):
    """The shipped model `name` (default: the best shipped one), in eval mode on `device`."""
    return load_weights(_shipped_path(name), device=device)


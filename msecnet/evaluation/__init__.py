"""Evaluation with the field's protocol (MSECNet.md section 6) on the PCPNet layout (real PCPNet, the
PCPNet-like suite, any subset of their lists) or on a user's folder of clouds with ground truth.

`predict_normals` is the one place where a method name becomes normals; `msecnet evaluate` and
`msecnet predict` both go through it."""
import hashlib
import json
import os
import sys
import time
import zipfile

import numpy as np

from .. import io
from ..data.pcpnet import available_lists, list_path
from ..data.suite import TEST_LISTS
from ..utils import TooFewPointsError
from . import metrics

METHODS = ("msecnet", "pca", "jet")
LIST_LABELS = {"testset_no_noise": "No noise", "testset_low_noise": "Low noise", "testset_med_noise": "Med noise",
               "testset_high_noise": "High noise", "testset_vardensity_striped": "Striped",
               "testset_vardensity_gradient": "Gradient"}
PROTOCOL_LISTS = tuple(name for name, _ in TEST_LISTS)
FOLDER_LIST = "folder"


def predict_normals(points, method, k=None, device=None, query_idx=None, **model_kwargs):
    """Unit normals (numpy float32) of `points` by `method`: "pca"/"jet" (msecnet.baselines, k
    neighbours) or "msecnet" (msecnet.inference.estimate_normals; model_kwargs such as model=... go
    to it). With `query_idx`, only those rows are returned (classical methods compute only them)."""
    points = np.ascontiguousarray(points)
    if method in ("pca", "jet"):
        if model_kwargs:
            raise ValueError(f"{method} takes no model options (got {', '.join(model_kwargs)})")
        from ..baselines import estimate_normals_classical  # which centres and scales the points itself
        if device is not None:  # the checks estimate_normals makes: a missing GPU is said plainly
            from ..inference.estimate import _resolve_device
            device = _resolve_device(device, None, None)
        normals = estimate_normals_classical(points, method, k, query_idx=query_idx, device=device)
        return normals.float().cpu().numpy()
    if method == "msecnet":
        if k is not None:  # as the classical methods refuse model options: no silent no-op
            raise ValueError(f"msecnet takes no k (its neighbourhoods are its patches; see patch_size), got k={k!r}")
        from ..inference import estimate_normals  # which centres and scales float64 points itself
        normals = np.asarray(estimate_normals(points, device=device, **model_kwargs), dtype=np.float32)
        return normals if query_idx is None else normals[query_idx]
    raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")


# ------------------------------------------------------------------------------------ the data
def resolve_lists(data_dir, lists=None):
    """{list name: [cloud names]}: the given lists (names or paths), else the protocol's six test
    lists that exist, else every cloud of the folder that has ground-truth normals."""
    if lists:
        resolved = {}
        for entry in lists:
            path = list_path(data_dir, entry)
            resolved[os.path.splitext(os.path.basename(path))[0]] = io.read_list(path)
        return resolved
    found = available_lists(data_dir)
    present = {name: io.read_list(found[name]) for name in PROTOCOL_LISTS if name in found}
    if present:
        return present
    clouds = folder_clouds(data_dir)
    if not clouds:
        raise FileNotFoundError(f"{data_dir} has none of the test lists ({', '.join(PROTOCOL_LISTS)}) and no "
                                "clouds with ground-truth normals (.xyz + .normals, or .ply/.npz/.txt with normals)")
    return {FOLDER_LIST: clouds}


def folder_clouds(data_dir):
    """Cloud files in data_dir that carry normals: name.xyz with name.normals (listed as `name`),
    or .ply / .npz / .txt / .pts / .npy files (listed by file name) that hold normals."""
    names = []
    for f in sorted(os.listdir(data_dir)):
        stem, ext = os.path.splitext(f)
        if ext == ".xyz":
            if os.path.isfile(os.path.join(data_dir, stem + ".normals")):
                names.append(stem)
        elif ext in io.CLOUD_EXTENSIONS:
            try:
                if io.read_point_cloud(os.path.join(data_dir, f))[1] is not None:
                    names.append(f)
            except (io.CloudFormatError, OSError):
                continue
    return names


def load_cloud(data_dir, name):
    """(points, normals or None, eval indices or None) of a listed cloud: PCPNet files `name.*`, or a
    cloud file `name` with an optional `<stem>.pidx` beside it."""
    if os.path.splitext(name)[1] in io.CLOUD_EXTENSIONS and os.path.isfile(os.path.join(data_dir, name)):
        points, normals = io.read_point_cloud(os.path.join(data_dir, name))
        pidx_path = os.path.join(data_dir, os.path.splitext(name)[0] + ".pidx")
        pidx = io.read_index_file(pidx_path, len(points)) if os.path.isfile(pidx_path) else None
        return points, normals, pidx
    shape = io.read_pcpnet_shape(data_dir, name, fields=("normals", "pidx"))
    return shape.points, shape.normals, shape.pidx


# ------------------------------------------------------------------- scores kept for a resume
def _setting(method, k, device, full_cloud, model_kwargs):
    """A digest of everything that decides a cloud's score besides the cloud: the package version,
    the method and its options, the device type, and the network's weights (their tensors, so the
    shipped default, the same weights by name and an exported copy of them share a stamp)."""
    import torch

    from .. import __version__
    digest = hashlib.sha256(repr((__version__, method, k, torch.device(device).type if device else None,
                                  full_cloud)).encode())
    for key, value in sorted(model_kwargs.items()):
        if isinstance(value, torch.nn.Module):
            for tensor_name, tensor in value.state_dict().items():
                digest.update(repr((tensor_name, tensor.dtype, tuple(tensor.shape))).encode())
                digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        else:
            digest.update(repr((key, value)).encode())
    return digest.hexdigest()


def _cloud_stamp(data_dir, name, setting):
    """The setting digest extended by the size and modification time of the cloud's files."""
    digest = hashlib.sha256(setting.encode())
    for path in (name, name + ".xyz", name + ".normals", name + ".pidx", os.path.splitext(name)[0] + ".pidx"):
        full = os.path.join(data_dir, path)
        if os.path.isfile(full):
            st = os.stat(full)
            digest.update(repr((path, st.st_size, st.st_mtime_ns)).encode())
    return digest.hexdigest()


def _kept_path(done_dir, name):
    return os.path.join(done_dir, name.replace(os.sep, "_") + ".npz")


def _keep(done_dir, name, stamp, kept):
    result, errors, query, points = kept
    os.makedirs(done_dir, exist_ok=True)
    io.atomic_write(_kept_path(done_dir, name), lambda f: np.savez(
        f, stamp=np.array(stamp), result=np.array(json.dumps(result)), errors=errors, query=query, points=points),
        overwrite=True)


def _load_kept(done_dir, name, stamp):
    """(result, errors, query, points) kept for this stamp, or None (absent, stale or unreadable)."""
    try:
        with np.load(_kept_path(done_dir, name)) as kept:
            if str(kept["stamp"]) != stamp:
                return None
            result = json.loads(str(kept["result"]))
            result["pgp"] = {t: result["pgp"][str(t)] for t in metrics.PGP_THRESHOLDS}  # JSON keys are text
            return result, kept["errors"], kept["query"], kept["points"]
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


# ------------------------------------------------------------------------------- the protocol
def evaluate_cloud(points, normals, pidx, method, k=None, device=None, full_cloud=False, **model_kwargs):
    """Score one cloud on its evaluation indices (all points when it has none). The classical
    methods estimate only those points unless `full_cloud` (then the time is that of the whole cloud)."""
    query = np.arange(len(points)) if pidx is None else pidx
    start = time.perf_counter()
    if full_cloud:
        pred = predict_normals(points, method, k, device, **model_kwargs)[query]
    else:
        pred = predict_normals(points, method, k, device, query_idx=query, **model_kwargs)
    seconds = time.perf_counter() - start
    errors = metrics.angle_errors(pred, normals[query])
    return {"rmse": metrics.rmse(errors), "pgp": metrics.pgp(errors), "n_eval": int(len(query)),
            "seconds": round(seconds, 4)}, errors, query


def evaluate(data_dir, lists=None, method="pca", k=None, device=None, show_progress=True, full_cloud=False,
             done_dir=None, reuse=False, **model_kwargs):
    """Run the protocol: per shape RMSE and PGP on its evaluation indices, per list the mean over its
    shapes, and the average of the six protocol lists when all six were scored. Returns
    (results dict, {cloud: (errors, indices, points)}) ; clouds without ground truth are skipped and
    named under each list's "skipped". With `done_dir`, each cloud's score is kept there as soon as
    it is done; with `reuse` as well, a score kept by a run with the same method, settings, model
    and cloud files is taken instead of scoring that cloud again (an interrupted run resumes)."""
    from ..utils import progress
    plan = resolve_lists(data_dir, lists)
    if method == "msecnet" and model_kwargs.get("model") is None:  # the default, loaded once, not once a cloud
        from ..pretrained import load_pretrained
        model_kwargs = dict(model_kwargs, model=load_pretrained())
    shapes, per_point, skipped = {}, {}, {}
    names = list(dict.fromkeys(n for clouds in plan.values() for n in clouds))
    setting = _setting(method, k, device, full_cloud, model_kwargs) if done_dir else None
    bar_shown = show_progress and sys.stderr.isatty()
    for i, name in enumerate(progress(names, desc=f"evaluate {method}", unit="cloud",
                                      disable=None if show_progress else True)):
        stamp = setting and _cloud_stamp(data_dir, name, setting)
        kept = _load_kept(done_dir, name, stamp) if reuse and stamp else None
        if kept is None:
            try:
                points, normals, pidx = load_cloud(data_dir, name)
            except FileNotFoundError as exc:
                skipped[name] = f"missing: {exc}"
                continue
            except io.CloudFormatError as exc:  # one broken cloud does not stop the run; the report names it
                skipped[name] = f"unreadable: {exc}"
                continue
            if normals is None:
                skipped[name] = "no ground-truth normals"
                continue
            unusable = metrics.unscorable_rows(normals if pidx is None else normals[pidx])
            if unusable:  # checked before the estimate, which may take minutes
                skipped[name] = f"{unusable} ground-truth normals of zero length or NaN/Inf"
                continue
            try:
                result, errors, query = evaluate_cloud(points, normals, pidx, method, k, device, full_cloud,
                                                       **model_kwargs)
            except TooFewPointsError as exc:
                skipped[name] = f"too small: {exc}"
                continue
            kept = result, errors.astype(np.float32), query, points[query]
            if stamp:
                _keep(done_dir, name, stamp, kept)
        shapes[name] = kept[0]
        per_point[name] = kept[1:]
        if show_progress and not bar_shown:  # no terminal for a bar (a log file): one line per cloud
            print(f"evaluate {method}: {i + 1}/{len(names)} {name}: RMSE {kept[0]['rmse']:.2f} deg "
                  f"({kept[0]['seconds']:.1f} s)", file=sys.stderr, flush=True)
    list_results = {}
    for list_name, clouds in plan.items():
        scored = [c for c in clouds if c in shapes]
        entry = {"label": LIST_LABELS.get(list_name, list_name), "clouds": scored,
                 "skipped": {c: skipped[c] for c in clouds if c in skipped}}
        if scored:
            entry["mean_rmse"] = float(np.mean([shapes[c]["rmse"] for c in scored]))
            entry["pgp"] = {a: float(np.mean([shapes[c]["pgp"][a] for c in scored])) for a in metrics.PGP_THRESHOLDS}
            entry["seconds"] = round(sum(shapes[c]["seconds"] for c in scored), 3)
        list_results[list_name] = entry
    complete = all(list_results.get(n, {}).get("mean_rmse") is not None and not list_results[n]["skipped"]
                   for n in PROTOCOL_LISTS)
    average = float(np.mean([list_results[n]["mean_rmse"] for n in PROTOCOL_LISTS])) if complete else None
    results = {"method": method, "k": k if method != "msecnet" else None, "data_dir": os.path.abspath(data_dir),
               "timed": "whole clouds" if full_cloud or method == "msecnet" else "evaluation points only",
               "lists": list_results, "average": average, "shapes": shapes,
               "pgp_thresholds": list(metrics.PGP_THRESHOLDS)}
    return results, per_point

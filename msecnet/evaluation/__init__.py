"""Evaluation with the field's protocol (MSECNet.md section 6) on the PCPNet layout (real PCPNet, the
PCPNet-like suite, any subset of their lists) or on a user's folder of clouds with ground truth.

`predict_normals` is the one place where a method name becomes normals; `msecnet evaluate` and
`msecnet predict` both go through it."""
import os
import time

import numpy as np

from .. import io
from ..data.pcpnet import available_lists, list_path
from ..data.suite import TEST_LISTS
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
    points = np.ascontiguousarray(points, dtype=np.float32)
    if method in ("pca", "jet"):
        if model_kwargs:
            raise ValueError(f"{method} takes no model options (got {', '.join(model_kwargs)})")
        from ..baselines import estimate_normals_classical
        normals = estimate_normals_classical(points, method, k, query_idx=query_idx, device=device)
        return normals.float().cpu().numpy()
    if method == "msecnet":
        from ..inference import estimate_normals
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
                if io.read_point_cloud(os.path.join(data_dir, f), use_cache=False)[1] is not None:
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
             **model_kwargs):
    """Run the protocol: per shape RMSE and PGP on its evaluation indices, per list the mean over its
    shapes, and the average of the six protocol lists when all six were scored. Returns
    (results dict, {cloud: (errors, indices, points)}) ; clouds without ground truth are skipped and
    named under each list's "skipped"."""
    from ..utils import progress
    plan = resolve_lists(data_dir, lists)
    shapes, per_point, skipped = {}, {}, {}
    names = list(dict.fromkeys(n for clouds in plan.values() for n in clouds))
    for name in progress(names, desc=f"evaluate {method}", unit="cloud", disable=None if show_progress else True):
        try:
            points, normals, pidx = load_cloud(data_dir, name)
        except FileNotFoundError as exc:
            skipped[name] = f"missing: {exc}"
            continue
        if normals is None:
            skipped[name] = "no ground-truth normals"
            continue
        result, errors, query = evaluate_cloud(points, normals, pidx, method, k, device, full_cloud, **model_kwargs)
        shapes[name] = result
        per_point[name] = (errors.astype(np.float32), query, points[query])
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

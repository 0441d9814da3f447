"""Evaluation output: the paper's Table 1 layout (markdown), per-shape tables, JSON, per-point errors,
PGP curves and per-shape angle-error renders (matplotlib, Agg; `pip install msecnet[viz]`)."""
import json
import os

import numpy as np

from .. import io
from ..utils import pyplot
from . import PROTOCOL_LISTS, metrics


def row_label(results):
    label = {"pca": "PCA", "jet": "Jet", "msecnet": "MSECNet"}.get(results["method"], results["method"])
    return f"{label} (k={results['k']})" if results.get("k") else label


def _columns(results_list):
    """The protocol lists in paper order, then any other list that was scored."""
    names = [n for n in PROTOCOL_LISTS if any(n in r["lists"] for r in results_list)]
    for r in results_list:
        names += [n for n in r["lists"] if n not in names]
    return names


def table_markdown(results_list, seconds=False):
    """Table 1: one row per run, angle RMSE per list and the 6-list average ('-' when incomplete)."""
    cols = _columns(results_list)
    labels = [next(r["lists"][c]["label"] for r in results_list if c in r["lists"]) for c in cols]
    head = ["Method"] + labels + ["Average"] + (["Time (s)"] if seconds else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results_list:
        cells = [row_label(r)]
        for c in cols:
            v = r["lists"].get(c, {}).get("mean_rmse")
            cells.append("-" if v is None else f"{v:.2f}")
        cells.append("-" if r.get("average") is None else f"{r['average']:.2f}")
        if seconds:
            cells.append(f"{sum(s['seconds'] for s in r['shapes'].values()):.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def pgp_markdown(results):
    th = results["pgp_thresholds"]
    lines = ["| List | " + " | ".join(f"PGP({a})" for a in th) + " |", "|" + "---|" * (len(th) + 1)]
    for name, entry in results["lists"].items():
        if "pgp" in entry:
            lines.append(f"| {entry['label']} | " + " | ".join(f"{entry['pgp'][a]:.3f}" for a in th) + " |")
    return "\n".join(lines) + "\n"


def shapes_markdown(results):
    lines = ["| Cloud | RMSE | PGP(10) | eval points | seconds |", "|---|---|---|---|---|"]
    for name, s in results["shapes"].items():
        lines.append(f"| {name} | {s['rmse']:.2f} | {s['pgp'][10]:.3f} | {s['n_eval']} | {s['seconds']:.2f} |")
    return "\n".join(lines) + "\n"


def report_markdown(results):
    skipped = {c: why for e in results["lists"].values() for c, why in e["skipped"].items()}
    text = [f"# Normal estimation: {row_label(results)} on {results['data_dir']}", "",
            "Unoriented angle RMSE in degrees on each cloud's evaluation indices; list = mean over its clouds;",
            "Average = mean of the six protocol lists (shown only when all six were scored).", "",
            table_markdown([results], seconds=True), "## PGP (share of points with error below the angle)", "",
            pgp_markdown(results), "## Per cloud", "", shapes_markdown(results)]
    if skipped:
        text += ["## Skipped", ""] + [f"- {c}: {why}" for c, why in skipped.items()] + [""]
    return "\n".join(text)


def write_json(path, results, overwrite=True):
    text = json.dumps(results, indent=1)
    io.atomic_write(path, lambda f: f.write(text.encode()), overwrite=overwrite)


def write_errors(path, per_point, overwrite=True):
    """Per-point angle errors and their row indices, two arrays per cloud, in one .npz."""
    arrays = {}
    for name, (errors, query, _) in per_point.items():
        arrays[f"{name}/errors"] = errors
        arrays[f"{name}/indices"] = query
    io.atomic_write(path, lambda f: np.savez_compressed(f, **arrays), overwrite=overwrite)


# --------------------------------------------------------------------------------------- pictures
def _save(fig, path):
    io.atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110, bbox_inches="tight"), overwrite=True)


def plot_pgp_curves(path, results, per_point):
    """PGP curve (share of points under each angle, 0-90 degrees) per list."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.2))
    for name, entry in results["lists"].items():
        if not entry["clouds"]:
            continue
        errors = np.concatenate([per_point[c][0] for c in entry["clouds"]])
        angles, share = metrics.pgp_curve(errors)
        ax.plot(angles, share, label=entry["label"])
    ax.set_xlabel("angle threshold (degrees)")
    ax.set_ylabel("share of good points")
    ax.set_xlim(0, 90)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"PGP curves: {row_label(results)}")
    _save(fig, path)
    plt.close(fig)


def render_errors(path, name, points, errors, rmse, max_angle=60.0):
    """Evaluation points seen along the cloud's smallest principal axis, coloured by angle error
    (the kind of picture in MSECNet's Fig. 5); far points are drawn first so near ones stay visible."""
    plt = pyplot()
    pts = np.asarray(points, dtype=np.float64)
    centred = pts - pts.mean(0)
    axes = np.linalg.svd(centred, full_matrices=False)[2]
    view = centred @ axes.T  # columns: largest, middle, smallest spread
    order = np.argsort(view[:, 2])
    fig, ax = plt.subplots(figsize=(4.2, 4.2))
    sc = ax.scatter(view[order, 0], view[order, 1], c=np.asarray(errors)[order], s=3, cmap="jet",
                    vmin=0, vmax=max_angle, linewidths=0)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(f"{name}\nRMSE {rmse:.2f}°", fontsize=9)
    fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.02, label="angle error (degrees)")
    _save(fig, path)
    plt.close(fig)


def write_report(out_dir, results, per_point, figures=True):
    """report.md, results.json, errors.npz and, with figures, pgp.png and renders/<cloud>.png."""
    os.makedirs(out_dir, exist_ok=True)
    md = report_markdown(results)
    io.atomic_write(os.path.join(out_dir, "report.md"), lambda f: f.write(md.encode()), overwrite=True)
    write_json(os.path.join(out_dir, "results.json"), results)
    write_errors(os.path.join(out_dir, "errors.npz"), per_point)
    if figures:
        plot_pgp_curves(os.path.join(out_dir, "pgp.png"), results, per_point)
        for name, (errors, _, points) in per_point.items():
            render_errors(os.path.join(out_dir, "renders", name + ".png"), name, points, errors,
                          results["shapes"][name]["rmse"])
    return md

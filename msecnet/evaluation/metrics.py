"""The metrics every normal-estimation paper reports (MSECNet.md section 6): unoriented angle errors,
per-shape angle RMSE, PGP(alpha) = share of points with an error below alpha degrees."""
import numpy as np

PGP_THRESHOLDS = (5, 10, 15, 20, 25, 30)


def unscorable_rows(v):
    """How many rows of (n, 3) normals `v` cannot be scored: NaN/Inf or of zero length."""
    v = np.asarray(v, dtype=np.float64)
    return int((~np.isfinite(v).all(1) | (v == 0).all(1)).sum())


def _unit(v, name):
    v = np.asarray(v, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {v.shape}")
    if unscorable := unscorable_rows(v):
        raise ValueError(f"{name}: {unscorable} of {len(v)} are of zero length or NaN/Inf; cannot score them")
    v = v / np.abs(v).max(1, keepdims=True)  # so that the squares of tiny vectors do not underflow
    return v / np.sqrt((v * v).sum(1))[:, None]


def angle_errors(pred, gt, oriented=False):
    """Degrees between predicted and true normals: unoriented, arccos(clip(|n . n_hat|, 0, 1)), as
    the field scores normals; with `oriented=True` a flipped sign counts as a 180-degree error."""
    pred, gt = _unit(pred, "predicted normals"), _unit(gt, "ground-truth normals")
    if pred.shape != gt.shape:
        raise ValueError(f"predicted normals {pred.shape} and ground truth {gt.shape} differ in shape")
    cos = (pred * gt).sum(1)
    return np.degrees(np.arccos(np.clip(cos if oriented else np.abs(cos), -1.0, 1.0)))


def rmse(errors):
    """Angle RMSE of one shape: sqrt(mean(theta^2))."""
    errors = np.asarray(errors, dtype=np.float64)
    return float(np.sqrt(np.mean(errors * errors)))


def pgp(errors, thresholds=PGP_THRESHOLDS):
    """{alpha: share of points with error < alpha}."""
    errors = np.asarray(errors, dtype=np.float64)
    return {int(a) if float(a).is_integer() else float(a): float(np.mean(errors < a)) for a in thresholds}


def pgp_curve(errors, max_angle=90.0, steps=181):
    """(angles, share below each angle) for plotting the PGP curve."""
    angles = np.linspace(0.0, max_angle, steps)
    errors = np.sort(np.asarray(errors, dtype=np.float64))
    return angles, np.searchsorted(errors, angles, side="left") / max(len(errors), 1)

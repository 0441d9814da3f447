"""Patches as MSECNet sees them (MSECNET.md §1): the k = 700 nearest neighbours of a centre (row 0
is the centre), translated to the centre, scaled into the unit ball and rotated into their PCA frame.
Shared by training and full-cloud inference; everything stays on the points' device."""
from dataclasses import dataclass

import torch

from .ops import knn, knn_dense_rows

PATCH_SIZE = 700


@dataclass
class Patches:
    idx: torch.Tensor       # (P, k) int64 rows of the point tensor; column 0 is the centre
    xyz: torch.Tensor       # (P, k, 3) normalised, PCA-rotated coordinates (the model's input)
    rotation: torch.Tensor  # (P, 3, 3) U with xyz = ((p - centre) / scale) @ U
    dist2: torch.Tensor     # (P, k) squared distances to the centre, in cloud units, ascending

    def to_frame(self, vectors):
        """Vectors (P, k, 3) in cloud axes -> patch frame (ground-truth normals for the loss)."""
        return vectors @ self.rotation

    def from_frame(self, vectors):
        """Vectors (P, k, 3) in the patch frame (predictions) -> cloud axes."""
        return vectors @ self.rotation.transpose(1, 2)


def pca_frames(xyz):
    """Rotation U (P, 3, 3) per patch: eigenvectors of the covariance about the patch mean, by
    decreasing eigenvalue, i.e. the left singular vectors of (P - m)^T."""
    centred = xyz - xyz.mean(dim=1, keepdim=True)
    cov = centred.transpose(1, 2) @ centred
    _, vectors = torch.linalg.eigh(cov.double())  # 3x3 in float64: cheap and stable
    return vectors.flip(-1).to(xyz.dtype)


def extract_patches(points, centers, k=PATCH_SIZE, offsets=None, center_offsets=None):
    """Build patches around `centers` (int64 rows of `points`, (n, 3)). For a packed batch of clouds
    pass their int32 cumulative `offsets` and the centres grouped by cloud with `center_offsets`."""
    if offsets is None and points.shape[0] < k:
        raise ValueError(
            f"the cloud has {points.shape[0]} points but a patch needs k={k}; MSECNet works on "
            f"clouds of at least {k} points (upsample the cloud, or pass a smaller patch size)")
    return patches_from_neighbourhoods(points, centers, *neighbourhoods(points, centers, k, offsets, center_offsets))


def patches_from_neighbourhoods(points, centers, idx, dist2):
    """The patches of `extract_patches` from neighbourhoods already found (`neighbourhoods`)."""
    local = points[idx] - points[centers].unsqueeze(1)
    scale = dist2[:, -1:].sqrt().clamp_min(torch.finfo(dist2.dtype).tiny).unsqueeze(-1).to(points.dtype)
    local = local / scale
    rotation = pca_frames(local)
    return Patches(idx=idx, xyz=local @ rotation, rotation=rotation, dist2=dist2)


def neighbourhoods(points, centers, k, offsets=None, center_offsets=None):
    """The k nearest rows of each centre, centre in column 0, and their squared distances; packed
    clouds as in `extract_patches`."""
    if offsets is None:  # one cloud: the equal-segment kNN (B = 1), planned without waiting for the device
        idx, dist2 = knn_dense_rows(points[centers].unsqueeze(0), points.unsqueeze(0), k)
    else:
        idx, dist2 = knn(points[centers], center_offsets, points, offsets, k)
    return _centre_first(idx, centers), dist2


def _centre_first(idx, centers):
    """kNN breaks distance ties by index, so a duplicate of the centre can come first; swap the
    centre itself into column 0 so row 0 of every patch is its centre, as the model expects."""
    first = idx[:, :1]
    swapped = torch.where(idx == centers.unsqueeze(1), first, idx)
    swapped[:, 0] = centers
    return swapped

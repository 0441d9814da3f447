"""Merging the per-patch predictions of every point (MSECNET.md §5.4).

Both merges fold a point's predictions in patch order (the cover's selection order), flipping each
raw prediction n to s·n with s = +1 when it agrees with the running value (dot >= 0, so the first
prediction keeps its sign) and -1 otherwise:
  "ema"  (the authors' implementation, default): pred <- 0.9·pred + 0.1·s·n
  "mean" (the paper's wording): pred <- pred + s·n, a sign-aligned sum, i.e. the mean once normalised.
A point occurs at most once per patch, so the order is fully defined by the patch order. The
definition (`fold_reference`) runs in waves: wave r updates every point's r-th prediction of the
batch at once (no point repeats within a wave). The `merge_fold` op (csrc/{cpu,cuda}/merge*) gives
the same bits with one pass in which every point folds its own entries: no host sync, no per-wave
launches.
"""
import torch

from ..ops import _backend
from ..ops._lib import ops, register_fake

MERGES = {"ema": (0.9, 0.1), "mean": (1.0, 1.0)}  # (decay of the running value, weight of a new one)
# Patches folded at once: each fold also costs a pass over all the cloud's points (its inverse map and
# the new running values), which for 10 M points and one batch of 128 patches outweighs the entries.
MERGE_CHUNK = 2048


class NormalMerger:
    """Running merge over batches of patches, fed in patch order; `result()` gives unit normals.
    Batches are buffered and folded MERGE_CHUNK patches at a time (any chunk gives the same bits)."""

    def __init__(self, num_points, device, merge="ema", chunk=MERGE_CHUNK):
        if merge not in MERGES:
            raise ValueError(f"unknown merge {merge!r}; choose one of {sorted(MERGES)}")
        self.decay, self.gain = MERGES[merge]
        self.chunk = chunk
        self.pred = torch.zeros(num_points, 3, dtype=torch.float32, device=device)
        self.count = torch.zeros(num_points, dtype=torch.int32, device=device)
        self.pending, self.pending_patches = [], 0

    def update(self, idx, normals):
        """Fold in patches idx (P, k) int64 rows with predictions normals (P, k, 3), in row order."""
        self.pending.append((idx.reshape(-1), normals.reshape(-1, 3).float()))
        self.pending_patches += idx.shape[0]
        if self.pending_patches >= self.chunk:
            self._fold_pending()

    def _fold_pending(self):
        if not self.pending:
            return
        rows, vectors = (torch.cat(parts) for parts in zip(*self.pending))
        self.pending, self.pending_patches = [], 0
        self.pred = fold(self.pred, rows, vectors, self.decay, self.gain)
        self.count.index_add_(0, rows, torch.ones_like(rows, dtype=torch.int32))

    def result(self):
        """Unit normals (n, 3) float32; every point must have received at least one prediction."""
        self._fold_pending()
        missing = (self.count == 0).nonzero().reshape(-1)
        if missing.numel():
            raise RuntimeError(f"{missing.numel()} points received no prediction (first rows: "
                               f"{missing[:10].tolist()}); the patch cover is incomplete")
        return torch.nn.functional.normalize(self.pred, dim=1)


def fold(pred, rows, vectors, decay, gain):
    """pred (n, 3) float32 with the entries (rows (E,) int64, vectors (E, 3) float32) folded in, each
    point's in entry order; returns the new pred. The compiled op or, on the reference backend,
    `fold_reference`."""
    if not _backend.native():
        return fold_reference(pred, rows, vectors, decay, gain)
    return ops().merge_fold(pred.contiguous(), rows.contiguous(), vectors.contiguous(), float(decay), float(gain))


@register_fake("merge_fold")
def _fold_fake(pred, rows, vectors, decay, gain):
    return torch.empty_like(pred)


def fold_reference(pred, rows, vectors, decay, gain):
    """`fold` in waves of tensor ops (one host sync for the wave sizes)."""
    pred = pred.clone()
    by_point = torch.sort(rows, stable=True)  # groups a point's entries, keeping entry order
    sorted_rows = by_point.values
    pos = torch.arange(rows.numel(), device=rows.device)
    wave = pos - torch.searchsorted(sorted_rows, sorted_rows)  # the entry's rank within its point
    by_wave = torch.sort(wave, stable=True)
    entries = by_point.indices[by_wave.indices]
    sizes = torch.bincount(by_wave.values).tolist()
    wave_rows, wave_vectors = rows[entries], vectors[entries]  # gathered once; each wave is a slice
    begin = 0
    for size in sizes:
        r, n = wave_rows[begin:begin + size], wave_vectors[begin:begin + size]
        begin += size
        current = pred[r]
        sign = torch.where((current * n).sum(1, keepdim=True) < 0, -1.0, 1.0)
        pred[r] = decay * current + gain * sign * n
    return pred

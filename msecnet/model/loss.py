"""The training loss of MSECNet (MSECNET.md §4), on raw (unnormalised) predictions."""
import torch


def normal_loss(pred, target, return_terms=False):
    """mean_i min(|n̂_i - n_i|², |n̂_i + n_i|²) + mean_i |n̂_i x n_i| over all points of all patches.

    pred: raw predictions (..., 3); target: unit normals (..., 3) in the same frame. Computed in
    float32 (or float64) whatever the autocast dtype. With return_terms, also returns the
    regression and sine terms."""
    if pred.shape != target.shape or pred.shape[-1] != 3:
        raise ValueError(f"pred and target must both be (..., 3) of one shape; got {tuple(pred.shape)} and {tuple(target.shape)}")
    dtype = torch.promote_types(torch.promote_types(pred.dtype, target.dtype), torch.float32)
    pred, target = pred.to(dtype).reshape(-1, 3), target.to(dtype).reshape(-1, 3)
    reg = torch.minimum((pred - target).square().sum(-1), (pred + target).square().sum(-1)).mean()
    sin = torch.linalg.vector_norm(torch.linalg.cross(pred, target, dim=-1), dim=-1).mean()
    total = reg + sin
    return (total, reg, sin) if return_terms else total

"""Full-cloud inference: the patch cover, the batched forward and the per-point merge."""
from .cover import cover_reference, patch_cover
from .estimate import PRECISIONS, estimate_normals
from .merge import MERGES, NormalMerger

__all__ = ["estimate_normals", "patch_cover", "cover_reference", "NormalMerger", "MERGES", "PRECISIONS"]

"""msecnet: MSECNet surface normals for point clouds, on hand-written CPU and CUDA kernels."""
import os
import sys

# A forward pass on the CPU allocates tensors of hundreds of MB and touches each once; on 4 KB pages
# that first touch (page faults) took 4-17 % of a CPU run (RESULTS.md). torch's CPU allocator backs
# blocks of 2 MB and more with transparent huge pages when this is set before torch loads (it reads
# it once): set here unless the caller chose, or torch came first (then export it yourself, README).
if "torch" not in sys.modules:
    os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

from . import ops  # noqa: E402
from .inference import estimate_normals  # noqa: E402
from .model import MSECNet, MSECNetConfig  # noqa: E402
from .pretrained import load_pretrained  # noqa: E402

__version__ = "0.1.0"

__all__ = ["ops", "estimate_normals", "MSECNet", "MSECNetConfig", "load_pretrained", "__version__"]

"""msecnet: MSECNet surface normals for point clouds, on hand-written CPU and CUDA kernels."""
from . import ops

__version__ = "0.1.0"

"""msecnet: MSECNet surface normals for point clouds, on hand-written CPU and CUDA kernels."""
from . import ops
from .inference import estimate_normals
from .model import MSECNet, MSECNetConfig
from .pretrained import load_pretrained

__version__ = "0.1.0"

__all__ = ["ops", "estimate_normals", "MSECNet", "MSECNetConfig", "load_pretrained", "__version__"]

"""Point ops on hand-written CPU/CUDA kernels (torch.ops.msecnet.*), each beside the pure-PyTorch
reference that defines it. `set_backend("reference")` / `use_backend(...)` switch every op to the
references."""
from ._backend import get_backend, set_backend, use_backend
from ._lib import has_cuda_kernels
from .aggregate import (edge_relu_mean, edge_relu_mean_reference, gather_max, gather_max_reference,
                        gather_offset_linear, gather_offset_linear_reference, neighbour_max,
                        neighbour_max_reference)
from .interpolate import (interpolate, interpolate_reference, inverse_distance_weights,
                          three_nn_interpolate, three_nn_interpolate_packed)
from .neighbors import knn, knn_dense, knn_dense_rows, knn_reference
from .sampling import fps, fps_dense, fps_reference

__all__ = [
    "get_backend", "set_backend", "use_backend", "has_cuda_kernels",
    "fps", "fps_dense", "fps_reference",
    "knn", "knn_dense", "knn_dense_rows", "knn_reference",
    "interpolate", "interpolate_reference", "inverse_distance_weights",
    "three_nn_interpolate", "three_nn_interpolate_packed",
    "edge_relu_mean", "edge_relu_mean_reference", "gather_max", "gather_max_reference",
    "gather_offset_linear", "gather_offset_linear_reference", "neighbour_max", "neighbour_max_reference",
]

"""Input checks shared by the ops' Python entry points. Messages name the argument, what was
wrong and what to do, because these are the errors users see first."""
import numbers

import torch

_FLOAT_DTYPES_CPU = (torch.float32, torch.float64)
_FLOAT_DTYPES_CUDA = (torch.float32, torch.float16, torch.bfloat16, torch.float64)


def is_integer(value):
    """An int or a numpy integer (torch takes them); True is an int to Python but surely a mistake."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def is_real(value):
    """A real number, numpy's included; not a bool (a number to Python, surely a mistake)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_integer(name, value, minimum=1):
    if not is_integer(value) or value < minimum:
        want = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise ValueError(f"{name} must be {want}, got {value!r}")


def check_points(name, points, dims=2, on_device=True):
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if points.dim() != dims or points.shape[-1] != 3:
        want = "(n, 3)" if dims == 2 else "(B, N, 3)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(points.shape)}")
    check_float(name, points)
    # On CUDA this check costs a device->host sync: the packed entry points (called once per cloud)
    # pay it; the dense forms the model calls in every forward pass it with on_device=False, and
    # the model's own entry points (estimate_normals, the training data) validate clouds once.
    # Under torch.compile value checks would break the graph: they run eagerly only.
    if _inspect_values(points, on_device) and not bool(torch.isfinite(points).all()):
        bad = (~torch.isfinite(points)).any(-1).reshape(-1).nonzero().reshape(-1)[:5].tolist()
        raise ValueError(
            f"{name} contains NaN or Inf coordinates (first bad rows: {bad}); "
            "remove or repair those points first")


def _inspect_values(t, on_device=False):
    """Whether value checks (finite, sorted, in range) run: outside torch.compile, on CPU tensors,
    and on device tensors where the caller accepts a sync."""
    return (t.device.type == "cpu" or on_device) and t.numel() > 0 and not torch.compiler.is_compiling()


def check_float(name, t):
    allowed = _FLOAT_DTYPES_CUDA if t.is_cuda else _FLOAT_DTYPES_CPU
    if t.dtype not in allowed:
        names = ", ".join(str(d).replace("torch.", "") for d in allowed)
        raise TypeError(f"{name} has dtype {t.dtype}; on {t.device.type} use one of {names}")


def check_offsets(name, offsets, device, num_rows=None):
    if not isinstance(offsets, torch.Tensor) or offsets.dim() != 1:
        raise ValueError(f"{name} must be a 1-D int32 tensor of cumulative segment ends")
    if offsets.dtype != torch.int32:
        raise TypeError(f"{name} must be int32 (cumulative segment ends), got {offsets.dtype}")
    if offsets.device != device:
        raise ValueError(f"{name} is on {offsets.device} but the points are on {device}; move it")
    if _inspect_values(offsets):
        if bool((offsets[1:] < offsets[:-1]).any()) or int(offsets[0]) < 0:
            raise ValueError(f"{name} must be non-decreasing cumulative ends, got {offsets.tolist()[:8]}")
        if num_rows is not None and int(offsets[-1]) != num_rows:
            raise ValueError(f"{name}[-1] = {int(offsets[-1])} must equal the number of rows ({num_rows})")


def check_same_device(**tensors):
    devices = {name: t.device for name, t in tensors.items()}
    if len(set(devices.values())) > 1:
        listed = ", ".join(f"{n} on {d}" for n, d in devices.items())
        raise ValueError(f"all inputs must be on one device: {listed}")


def check_index(name, idx, num_rows):
    if not isinstance(idx, torch.Tensor) or idx.dtype != torch.int64:
        raise TypeError(f"{name} must be an int64 tensor of row indices")
    if _inspect_values(idx):
        lo, hi = int(idx.min()), int(idx.max())
        if lo < -1 or hi >= num_rows:
            raise IndexError(f"{name} holds indices in [{lo}, {hi}] but valid rows are -1 (none) to {num_rows - 1}")


def segment_offsets(sizes, device):
    """The int32 cumulative ends of packed segments of the given sizes (a host list or tensor)."""
    return torch.as_tensor(sizes, dtype=torch.int64).cumsum(0).to(torch.int32).to(device)


def dense_offsets(batch, n, device):
    """Offsets of B equal segments of n rows, made on the device (no host sync)."""
    return torch.arange(1, batch + 1, device=device, dtype=torch.int32) * n

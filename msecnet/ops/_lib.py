"""Loads the compiled extension once; every op module goes through `ops()`."""
import torch

try:
    from msecnet import _C  # noqa: F401  (loading it registers torch.ops.msecnet.*)
    _LOAD_ERROR = None
except ImportError as exc:  # a source checkout that was never built
    _LOAD_ERROR = exc


def ops():
    if _LOAD_ERROR is not None:
        raise RuntimeError(
            "msecnet's compiled kernels are not available (" + str(_LOAD_ERROR) + "). "
            "Install the package with `pip install --no-build-isolation .`, or run on the pure-PyTorch "
            "references with msecnet.ops.set_backend('reference').")
    return torch.ops.msecnet


def has_cuda_kernels():
    """True when this build of the extension contains the CUDA kernels."""
    if _LOAD_ERROR is not None:
        return False
    return torch._C._dispatch_has_kernel_for_dispatch_key("msecnet::knn", "CUDA")


def register_fake(name):
    """torch.library.register_fake for msecnet::name, skipped when the extension is not built."""
    def wrap(fn):
        if _LOAD_ERROR is None:
            torch.library.register_fake("msecnet::" + name)(fn)
        return fn
    return wrap


def register_python_autograd(name, backward, setup_context):
    """torch.library.register_autograd for msecnet::name whose backward is written in PyTorch ops
    (so it is differentiable itself), skipped when the extension is not built."""
    if _LOAD_ERROR is None:
        torch.library.register_autograd("msecnet::" + name, backward, setup_context=setup_context)


def register_autograd(name, backward, setup_context):
    """`register_python_autograd` for msecnet::name, whose backward kernel msecnet::name_backward is
    not differentiable itself: a double backward through it raises instead of autograd's silent
    None gradients (with only a deprecation warning)."""
    register_python_autograd(name, backward, setup_context)
    register_python_autograd(name + "_backward", _no_double_backward(name), None)


def _no_double_backward(name):
    def backward(ctx, *grads):
        raise RuntimeError(f"msecnet.{name} has no double backward (its backward kernel is not differentiable); "
                           "for higher-order gradients use the pure-PyTorch ops: msecnet.ops.use_backend('reference')")
    return backward

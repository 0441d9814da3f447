import os

import pytest
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
_SHARED_CANDIDATES = [os.environ.get("MSECNET_SHARED", ""), os.path.join(HERE, "..", "..", "shared"),
                      os.path.join(HERE, "..", ".carry", "shared"), "/work/shared"]


@pytest.fixture(scope="session")
def shared_dir():
    """The project's read-only reference folder (genuine PCPNet files, meshes); skips when absent."""
    for path in _SHARED_CANDIDATES:
        if path and os.path.isdir(os.path.join(path, "data", "pcpnet")):
            return os.path.abspath(path)
    pytest.skip("the shared reference data (../shared) is not present on this machine")


def _devices():
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices.append("cuda")
    return devices


@pytest.fixture(params=_devices())
def device(request):
    """Every op test runs on the CPU and, where a GPU is present, on CUDA."""
    if request.param == "cuda":
        from msecnet.ops import has_cuda_kernels
        if not has_cuda_kernels():
            pytest.skip("this build of msecnet has no CUDA kernels")
    return torch.device(request.param)


@pytest.fixture
def seed():
    """A fresh seed per test run, printed on failure so a failing case can be replayed."""
    s = int(os.environ.get("MSECNET_TEST_SEED", torch.seed() % (2**31)))
    torch.manual_seed(s)
    print(f"seed={s}")
    return s


@pytest.fixture
def built_backend():
    """The compiled kernels where this checkout has them, else the pure-PyTorch references (so the
    Python-level tests also run in an unbuilt source tree)."""
    from msecnet import ops
    from msecnet.ops import _lib

    with ops.use_backend("reference" if _lib._LOAD_ERROR is not None else "native"):
        yield ops.get_backend()

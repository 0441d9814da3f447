"""Which implementation the public ops run: the compiled kernels ("native") or the pure-PyTorch
references ("reference"). The references define the semantics; tests assert the kernels equal them,
and the model can run on either to show that the fast backend is a drop-in."""
import contextlib

_BACKENDS = ("native", "reference")
_current = "native"


def get_backend():
    return _current


def set_backend(name):
    global _current
    if name not in _BACKENDS:
        raise ValueError(f"unknown ops backend {name!r}; choose one of {_BACKENDS}")
    _current = name


@contextlib.contextmanager
def use_backend(name):
    """Run the enclosed code on the given ops backend, restoring the previous one afterwards."""
    previous = get_backend()
    set_backend(name)
    try:
        yield
    finally:
        set_backend(previous)


def native():
    return _current == "native"

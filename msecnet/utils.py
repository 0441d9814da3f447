"""Small shared helpers."""
import argparse
import hashlib
import sys


class TooFewPointsError(ValueError):
    """A cloud smaller than the method needs (one patch, or k neighbours): a property of that cloud,
    so a run over many clouds skips it and goes on."""


def file_sha256(path):
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def pyplot():
    """matplotlib.pyplot on the Agg backend, imported on first use."""
    try:
        import matplotlib
    except ImportError as exc:
        raise RuntimeError("rendering needs matplotlib: install it with `pip install msecnet[viz]` "
                           f"(import failed: {exc})") from exc
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def progress(iterable=None, total=None, desc=None, disable=None, unit="it"):
    """A tqdm progress bar when tqdm is installed (`pip install msecnet[progress]`), otherwise the
    iterable unchanged. Bars show only on a terminal unless `disable=False` is passed."""
    if disable is None:
        disable = not sys.stderr.isatty()
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return iterable if iterable is not None else _NoBar()
    return tqdm(iterable, total=total, desc=desc, disable=disable, unit=unit, dynamic_ncols=True)


def progress_write(message):
    """A line on stderr that does not tear a live progress bar (tqdm.write when tqdm is installed)."""
    try:
        from tqdm.auto import tqdm
    except ImportError:
        print(message, file=sys.stderr, flush=True)
        return
    tqdm.write(message, file=sys.stderr)


def close_at_count(bar):
    """Closes a bar whose total was an estimate at the count it reached, so that it ends full."""
    if getattr(bar, "total", None) is not None and not bar.disable:
        bar.total = bar.n
        bar.refresh()
    bar.close()


class _NoBar:
    """Stands in for a manually updated tqdm bar when tqdm is absent."""

    def update(self, n=1):
        pass

    def set_postfix(self, *args, **kwargs):
        pass

    def close(self):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def parse_device(device):
    """torch.device(device), with an unknown name said plainly rather than torch's list of 20 types."""
    import torch
    try:
        return torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {device!r}; use cpu, cuda or cuda:N") from None


def device_name(text):
    """argparse type of --device."""
    try:
        parse_device(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def positive_int(text):
    """argparse type of counts such as --batch-size and --k."""
    value = int(text) if text.lstrip("-").isdigit() else None
    if value is None or value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}")
    return value

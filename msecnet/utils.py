"""Small shared helpers."""
import sys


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

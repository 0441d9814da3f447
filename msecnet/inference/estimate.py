"""Full-cloud normal estimation with MSECNet (MSECNET.md §5): cover the cloud with 700-point patches,
run the model on batches of patches, rotate the predictions back and merge them per point.

Everything after loading runs on one device; memory is O(n) for the cloud plus O(batch_size) for the
patches in flight, so clouds of tens of millions of points stream through in batches.

The stages overlap: each pass of the cover yields its centres with their neighbourhoods, which become
patches without another search, and the network runs on them while the next pass is chosen. On CUDA
the cover and the patch building run on a high-priority stream of their own, whose host syncs (one
per pass) then wait only for that stream, not for the network's batches queued on the main one."""
import contextlib
import dataclasses
import time

import numpy as np
import torch

from ..model import MSECNet
from ..ops import _backend, _checks
from ..patches import PATCH_SIZE, Patches, patches_from_neighbourhoods
from ..utils import TooFewPointsError, close_at_count, parse_device, progress as progress_bar
from . import graphs
from .cover import cover_passes
from .merge import MERGES, NormalMerger

PRECISIONS = {"fp32": None, "tf32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
_SHOW_BAR_FROM = 20  # batches; shorter runs finish before a bar is worth drawing
# A smooth surface's cover puts each point in about 2.5-3 patches: the expected number of patches
# (known only once the cover is done) for the progress bar and the CUDA-graph decision.
_PATCHES_PER_POINT = 2.5
# Patches per forward pass unless the caller says: wide batches keep the GPU busy; on the CPU a batch
# of 16 keeps each layer's output small enough to come back from the heap, where a batch of 128 maps
# fresh memory for every layer and page-faults through it (17.0 against 21.6 s for 100 000 points at
# d_fused 256 on the 2-core machine, RESULTS.md).
_DEFAULT_BATCH_SIZE = {"cuda": 128, "cpu": 16}


def estimate_normals(points, model=None, device=None, precision="fp32", batch_size=None, merge="ema",
                     seed=0, progress=None, oriented=False, viewpoint=None, patch_size=PATCH_SIZE,
                     cuda_graphs=None, compile=False, cover_candidates=None, timings=None):
    """Unit normals (n, 3) of a point cloud, in the caller's type: a numpy array in gives a numpy
    array (float64 stays float64, else float32), a torch tensor gives a tensor of its dtype on its
    device.

    points: (n, 3) coordinates, n >= patch_size (700); duplicates are fine, NaN/Inf rows are refused.
    model: an MSECNet; None loads the best shipped one (`msecnet.load_pretrained()`). It is moved to
        `device` if needed and run in eval mode (its training flag is restored afterwards).
    device: where the work runs; None = the model's device when a model is given, else the tensor's
        device for a CUDA tensor, else CUDA when available, else the CPU.
    precision: "fp32" (strict float32), "tf32" (TF32 matmuls on CUDA; same as fp32 on the CPU),
        "bf16" or "fp16" (autocast, CUDA only). Cover and merge always run in float32.
    batch_size: patches per forward pass (bounds GPU memory: ~1.5 GB at d_fused=1024 in fp32 for 128);
        None = `default_batch_size(device)`: 128 on CUDA, 16 on the CPU.
    merge: "ema" (the authors' sign-aligned moving average, default) or "mean" (the paper's
        sign-aligned mean).
    seed: seeds the cover's tie-breaker, in [0, 2**32); a seed, precision and device give identical results.
    progress: None shows a bar for long runs on a terminal, True/False forces it on/off.
    oriented: False returns normals up to sign (what MSECNet estimates); True also makes the signs
        consistent and outward (`msecnet.surface.orient.orient_normals`, towards `viewpoint` if given).
    patch_size: points per patch; the shipped models were trained on 700.
    cuda_graphs: replay the forward pass as a CUDA graph (`msecnet.inference.graphs`; the eager
        results up to rounding, less CPU time per batch). None = on CUDA with our kernels when the
        cloud takes at least 3 batches or this configuration was recorded before; False = always eager.
    compile: run the network through torch.compile (inductor fuses the elementwise work around its
        matrix products); the first call for a model and batch size compiles for about a minute, so
        it pays off over many clouds or large ones. Equal to the eager results up to rounding.
    cover_candidates: (first, max) candidate counts of the cover's passes (`patch_cover`); None = its
        defaults. Any counts give the same cover and normals; they trade passes against pass sizes.
    timings: optional dict that receives seconds per stage ("cover", "patches", "forward",
        "merge"), with device synchronisation between stages (for benchmarks; slightly slower).
    """
    if model is not None and not isinstance(model, MSECNet):  # any other Module would give garbage, silently
        raise TypeError(f"model must be an MSECNet (msecnet.load_pretrained(name) loads shipped weights by name), "
                        f"got {type(model).__name__}")
    _checks.check_integer("patch_size", patch_size)
    tensor, restore = _as_tensor(points)
    _check_points(tensor, patch_size)
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {sorted(PRECISIONS)}")
    if merge not in MERGES:
        raise ValueError(f"unknown merge {merge!r}; choose one of {sorted(MERGES)}")
    if batch_size is not None:
        _checks.check_integer("batch_size", batch_size)
    if viewpoint is not None and not oriented:
        raise ValueError("viewpoint orients the normals; pass oriented=True as well")
    if cover_candidates is not None:
        if np.shape(cover_candidates) != (2,):
            raise ValueError(f"cover_candidates must be a pair (first, max) of positive integers, got {cover_candidates!r}")
        # an array's or tensor's truth value is ambiguous below, and a tensor's items are not integers
        cover_candidates = tuple(c.item() if isinstance(c, torch.Tensor) else c for c in cover_candidates)
    if timings is not None and not isinstance(timings, dict):  # not an AttributeError after the cover
        raise TypeError(f"timings must be a dict that receives seconds per stage, got {type(timings).__name__}")
    device = _resolve_device(device, model, tensor)
    batch_size = batch_size or default_batch_size(device)
    if PRECISIONS[precision] is not None and device.type != "cuda":
        raise ValueError(f"precision {precision!r} needs a CUDA device; on the CPU use fp32")
    if model is None:
        from ..pretrained import load_pretrained
        model = load_pretrained(device=device)
    modules = list(model.modules())  # walked once here for the device, the modes and the graph key
    tensors = graphs.model_tensors(modules)
    if any(t.device != device for t in tensors):  # .to() would also drop the kept eval weights
        model = model.to(device)
        tensors = graphs.model_tensors(modules)  # .to() replaces the buffers
    stage = _StageTimer(timings, device)

    xyz, inverse, _ = distinct_points(normalised(tensor, device))
    _check_count(tensor.shape[0], xyz.shape[0], patch_size)

    # eval mode for the call, each module's own mode after; setting modes walks every module (~0.5 ms
    # of host time while the GPU waits, at the start and at the end), so a model in eval mode is left alone
    modes = [(module, module.training) for module in modules]
    switch = any(training for _, training in modes)
    if switch:
        model.eval()
    try:
        with torch.inference_mode(), _tf32(False):  # patches, rotations and merge in strict fp32
            expected = -(-int(_PATCHES_PER_POINT * xyz.shape[0] / patch_size) // batch_size)  # batches
            forward = _BatchForward(model, precision, device, batch_size, patch_size, cuda_graphs, compile, expected,
                                    tensors)
            if progress is None:  # None lets the bar decide by whether stderr is a terminal
                hide = True if expected < _SHOW_BAR_FROM else None
            else:
                hide = not progress
            merger = NormalMerger(xyz.shape[0], device, merge)
            queue = _PatchQueue()
            cover = _SideStream(device)
            passes = cover_passes(xyz, patch_size, seed, *(cover_candidates or ()))
            bar = progress_bar(total=expected, desc="msecnet patches", unit="batch", disable=hide)
            while True:
                with cover:  # the next pass and its patches, beside the batches in flight
                    with stage("cover"):
                        found = next(passes, None)
                    if found is not None:
                        with stage("patches"):
                            queue.push(cover.hand_over(patches_from_neighbourhoods(xyz, *found)))
                while len(queue) >= batch_size or (found is None and len(queue)):
                    batch = queue.pop(batch_size)
                    with stage("forward"):
                        predicted = forward(batch.xyz).float()  # rotated back and merged in float32
                    with stage("merge"):
                        merger.update(batch.idx, batch.from_frame(predicted))
                    bar.update(1)
                if found is None:
                    break
            close_at_count(bar)  # `expected` is an estimate of the cover's patches
            normals = merger.result()[inverse]  # duplicates take their first copy's normal
    finally:
        if switch:
            for module, training in modes:
                module.training = training
    if oriented:
        from ..surface.orient import orient_normals
        normals = orient_normals(tensor, normals, viewpoint=viewpoint)
    return restore(normals)


class _PatchQueue:
    """Patches in selection order, pushed a cover pass at a time and popped a batch at a time."""

    def __init__(self):
        self.parts, self.size = [], 0

    def __len__(self):
        return self.size

    def push(self, patches):
        self.parts.append(patches)
        self.size += patches.idx.shape[0]

    def pop(self, count):
        taken, need = [], min(count, self.size)
        while need:
            part = self.parts[0]
            n = min(need, part.idx.shape[0])
            if n == part.idx.shape[0]:
                taken.append(self.parts.pop(0))
            else:
                taken.append(_slice(part, 0, n))
                self.parts[0] = _slice(part, n, part.idx.shape[0])
            need -= n
            self.size -= n
        if len(taken) == 1:
            return taken[0]
        return Patches(*(torch.cat([getattr(t, f) for t in taken]) for f in _PATCH_FIELDS))


_PATCH_FIELDS = tuple(f.name for f in dataclasses.fields(Patches))


def _slice(patches, start, stop):
    return Patches(*(getattr(patches, f)[start:stop] for f in _PATCH_FIELDS))


class _SideStream:
    """`with side:` runs work on a high-priority CUDA stream of its own (a no-op elsewhere), after
    what the current stream has queued; `hand_over(patches)` makes them safe to use on the main stream."""

    def __init__(self, device):
        self.stream = torch.cuda.Stream(device, priority=-1) if device.type == "cuda" else None
        if self.stream is not None:
            self.main = torch.cuda.current_stream(device)
            self.stream.wait_stream(self.main)  # the centred cloud was made on the main stream
        self._context = None

    def __enter__(self):
        if self.stream is not None:
            self._context = torch.cuda.stream(self.stream)
            self._context.__enter__()
        return self

    def __exit__(self, *exc):
        if self._context is not None:
            self._context.__exit__(*exc)
            self._context = None
        return False

    def hand_over(self, patches):
        """The main stream waits for the patches; their memory is not reused while it reads them."""
        if self.stream is not None:
            self.main.wait_stream(self.stream)
            for f in _PATCH_FIELDS:
                getattr(patches, f).record_stream(self.main)
        return patches


def normalised(points, device, dtype=torch.float32):
    """`dtype` points on `device`, centred on the per-axis median of their distinct coordinate values
    and scaled by a power of two to a half-extent in [0.5, 1). Normals do not depend on position or
    scale (patches are centred and scaled into the unit ball), but float32 does: the shift in float64
    keeps far-from-origin scans (UTM coordinates) precise, and the scale keeps squared distances from
    overflowing (extents near 1e20) or underflowing (near 1e-20), where every distance would tie and
    the cover would need one patch per point. The median, not the bounding box's midpoint, because a
    few far points (missing returns stored at the origin of a georeferenced scan) would put the
    midpoint halfway to them and round the scan itself to float32's steps there; distinct values,
    so that adding copies of existing points changes no bits. A power of two changes no rounding."""
    # moved, then widened: a host-side widening would double the bytes of the copy
    xyz = (points if isinstance(points, torch.Tensor) else array_tensor(points)).to(device).to(torch.float64)
    centre = _distinct_median(xyz)
    # halves, and the scale before the shift: reaches near the float64 limit (+-1.5e308) do not overflow
    half_reach = torch.maximum(xyz.amax(0) / 2 - centre / 2, centre / 2 - xyz.amin(0) / 2).max()
    # +1 for the halving; -1000 keeps 2**-exponent a float64 (coincident points all become 0 anyway)
    scale = 2.0 ** -max(int(torch.frexp(half_reach).exponent) + 1, -1000)
    return (xyz * scale - centre * scale).to(dtype)


def array_tensor(array, dtype=None):
    """torch.from_numpy of `array` (contiguous, `dtype`), copied when numpy marks it read-only (a memmap,
    np.load(mmap_mode="r"), a broadcast view): nothing here writes to it, but torch warns that writing
    would be undefined, which alarms whoever passed it."""
    array = np.ascontiguousarray(array, dtype=dtype)
    return torch.from_numpy(array if array.flags.writeable else array.copy())


def check_real(points):
    """Boolean and complex tensors would pass for coordinates after a cast (a lattice of 0s and 1s)."""
    if points.is_complex() or points.dtype == torch.bool:
        raise TypeError(f"points must hold real coordinates, got dtype {points.dtype}")


def _distinct_median(xyz):
    """(3,) the lower median of each column's distinct values, on the device without a host sync.
    Each axis is a row here: a scan down the columns of an (n, 3) tensor runs each column in one
    CUDA thread (12.9 ms a call for 100 000 points on an H200), a scan along rows is parallel."""
    values = torch.sort(xyz.T.contiguous(), dim=1).values
    new = torch.ones_like(values, dtype=torch.bool)
    new[:, 1:] = values[:, 1:] != values[:, :-1]
    rank = new.cumsum(1) - 1  # each value's rank among its axis's distinct values
    first_at_median = torch.searchsorted(rank, rank[:, -1:] // 2)  # (3, 1)
    return values.gather(1, first_at_median)[:, 0]


_SAME_WIDTH_INT = {torch.float16: torch.int16, torch.bfloat16: torch.int16, torch.float32: torch.int32,
                   torch.float64: torch.int64}


def distinct_points(xyz):
    """(the distinct rows of float `xyz` in their first copy's order, each row's index among them,
    the rows of those first copies).
    Exact duplicates carry no geometry, and the kNN breaks distance ties by index, so a patch around
    a cluster of coincident points (scanners store missing returns as the origin) holds only the
    cluster's first 700 copies: every other copy would need a patch of its own (3 000 copies at one
    spot turn a 20 000-point sphere's 72 patches into 2 600). Duplicates are estimated once instead;
    a cloud without them keeps every row in place, so its normals do not change. Stable sorts of the
    coordinates' bits, one per axis (no float comparison of the rows; +0.0 folds -0.0 in)."""
    n = xyz.shape[0]
    bits = (xyz + 0.0).view(_SAME_WIDTH_INT[xyz.dtype])
    order = torch.arange(n, device=xyz.device)
    for axis in (2, 1, 0):  # last key first: equal rows end up side by side, in row order
        order = order[torch.sort(bits[order, axis], stable=True).indices]
    run = bits[order]
    starts = torch.ones(n, dtype=torch.bool, device=xyz.device)
    starts[1:] = (run[1:] != run[:-1]).any(1)
    positions = torch.arange(n, device=xyz.device)
    group_start = torch.where(starts, positions, 0).cummax(0).values  # where each sorted row's group begins
    copy_of = torch.empty_like(order)
    copy_of[order] = order[group_start]  # the group's first row is its lowest: the sorts are stable
    kept = copy_of == positions
    first_rows = kept.nonzero().squeeze(1)  # the one host sync that xyz[kept] would make
    return xyz[first_rows], (kept.cumsum(0) - 1)[copy_of], first_rows


def _as_tensor(points):
    """(float tensor on the caller's device, function turning float32 normals into the caller's type)."""
    if isinstance(points, torch.Tensor):
        check_real(points)
        if points.is_meta:
            raise ValueError("points are on the 'meta' device, which holds no values; give a cpu or cuda tensor")
        out_dtype = points.dtype if points.is_floating_point() else torch.float32
        device = points.device
        return points.detach(), lambda n: _unit(n.to(device=device, dtype=out_dtype))
    array = np.asarray(points)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise TypeError(f"points must be a numeric (n, 3) array or tensor, got dtype {array.dtype}")
    out_dtype = torch.float64 if array.dtype == np.float64 else torch.float32
    # float32 stays float32 (`normalised` widens it on the device: half the bytes to copy there)
    return (array_tensor(array, np.float32 if array.dtype == np.float32 else np.float64),
            lambda n: _unit(n.to(dtype=out_dtype)).cpu().numpy())


def _unit(normals):
    """Renormalised in the caller's dtype, so float64 callers get unit length to float64 precision."""
    return torch.nn.functional.normalize(normals, dim=1)


def _check_points(points, patch_size):
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {tuple(points.shape)}")
    # A finite sum means finite coordinates (NaN and Inf propagate), in one pass that is much faster
    # than isfinite on the CPU (0.07 against 0.65 ms for 100 000 points); the rows are looked for only
    # when it is not (a sum of large finite values that overflows finds none, and passes).
    if not bool(torch.isfinite(points.sum())):
        bad = (~torch.isfinite(points)).any(1).nonzero().reshape(-1)
        if bad.numel():
            shown = ", ".join(str(r) for r in bad[:10].tolist()) + (", ..." if bad.numel() > 10 else "")
            raise ValueError(f"points has NaN or Inf coordinates in {bad.numel()} rows ({shown}); "
                             "remove or repair those rows first")
    _check_count(points.shape[0], points.shape[0], patch_size)


def _check_count(points, distinct, patch_size):
    """Refuses clouds with fewer distinct positions than a patch (checked before and after duplicates
    are removed: the first check needs no device work)."""
    if distinct < patch_size:
        have = "but" if distinct == points else f"but only {distinct} distinct positions;"
        raise TooFewPointsError(f"the cloud has {points} points {have} MSECNet needs at least {patch_size} (one "
                                "patch); use a classical estimator for tiny clouds (msecnet predict --method pca) or "
                                "a denser sampling")


def default_batch_size(device):
    """Patches per forward pass that `estimate_normals` takes on `device` when not told."""
    return _DEFAULT_BATCH_SIZE.get(torch.device(device).type, _DEFAULT_BATCH_SIZE["cuda"])


def _resolve_device(device, model, points):
    if device is not None:
        device = parse_device(device)
    elif model is not None:
        device = next(model.parameters()).device
    elif points.is_cuda:
        device = points.device
    else:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "meta":  # checked before the model moves: Module.to would drop its weights in place
        raise ValueError("device 'meta' holds no values; use cpu or cuda")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {str(device)!r} was asked for but this torch has no usable CUDA device; use the CPU "
                           "(--device cpu, or device=\"cpu\" in Python)")
    if device.type == "cuda" and device.index is None:  # "cuda" = the current device, as tensors name it
        device = torch.device("cuda", torch.cuda.current_device())
    return device


@contextlib.contextmanager
def _tf32(enabled):
    """TF32 matmuls and convolutions on or off inside, the caller's global setting restored after."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def _forward(model, xyz, precision, device):
    """The network alone runs in the chosen precision: fp32 strict, tf32, or bf16/fp16 autocast."""
    dtype = PRECISIONS[precision]
    # No autocast cache: each weight is cast once per pass anyway, and a CUDA graph capture needs it off.
    with _tf32(precision == "tf32"), torch.autocast(device.type, dtype=dtype, enabled=dtype is not None,
                                                   cache_enabled=False):
        return model(xyz)


class _BatchForward:
    """The network on one batch of patches: eagerly (compiled or not), or replayed from a CUDA graph.
    With `cuda_graphs` None, graphs are recorded on CUDA (with our kernels: the pure-PyTorch
    references read offsets back to the host, which a capture forbids) for runs of at least 3
    batches: each graph size is first run eagerly as the warm-up (and the compilation), then
    captured; recorded graphs are reused by later calls. A shorter last batch gets a graph of its
    own size only from the second time that size is asked for (a one-off cloud would pay a capture
    it never replays); until then it replays the full-batch graph, padded. tensors: the model's
    parameters and buffers (`graphs.model_tensors`) when the caller has them, for the graph key."""

    def __init__(self, model, precision, device, batch_size, patch_size, cuda_graphs, compile, num_batches,
                 tensors=None):
        self.model, self.precision, self.device, self.batch_size = model, precision, device, batch_size
        self.compile = compile
        self.net = torch.compile(model, dynamic=False) if compile else model
        self.config = (patch_size, precision, device, compile)  # with the size, what a graph is keyed on
        self.usable = cuda_graphs is not False and device.type == "cuda" and _backend.native()
        self.record = self.usable and (cuda_graphs or num_batches >= 3)
        self.graphs = {}  # graph size -> the recorded graph, for this call
        self.identity = graphs.identity(model, tensors) if self.usable else None  # once per call

    def graph_size(self, n):
        """Full batches replay the batch-size graph. A shorter last batch replays the smallest one
        whose size is a multiple of a quarter batch and holds it, rather than a whole padded batch
        (a 100 000-point cloud has 400 patches: 3 x 128 + 16). A compiled network keeps one size:
        every new size would compile again."""
        if self.compile:
            return self.batch_size
        quarter = max(1, self.batch_size // 4)
        return min(self.batch_size, -(-n // quarter) * quarter)

    def _graph(self, size):
        graph = self.graphs.get(size)
        if graph is None:
            graph = graphs.cached(self.model, size, *self.config, model_identity=self.identity)
        if graph is not None:
            self.graphs[size] = graph
        return graph

    def __call__(self, xyz):
        if not self.usable:
            return self.eager(xyz)
        size = self.graph_size(xyz.shape[0])
        graph = self._graph(size)
        if graph is None and size < self.batch_size and not (
                self.record and graphs.asked_before(self.model, size, *self.config, model_identity=self.identity)):
            size = self.batch_size
            graph = self._graph(size)
        if graph is not None:
            return graph(xyz)
        if not self.record:
            return self.eager(xyz)
        raw = self.eager(graphs.pad(xyz, size))[:xyz.shape[0]]  # the warm-up, at the graph's size
        graph = graphs.capture(self.model, self.eager, size, *self.config, model_identity=self.identity)
        if graph is None:  # the capture failed (and warned): no further attempts in this call
            self.record = False
        else:
            self.graphs[size] = graph
        return raw

    def eager(self, xyz):
        if self.compile and xyz.shape[0] < self.batch_size:  # a new size would compile the network again
            return _forward(self.net, graphs.pad(xyz, self.batch_size), self.precision, self.device)[:xyz.shape[0]]
        return _forward(self.net, xyz, self.precision, self.device)


STAGE_PREFIX = "msecnet.stage."


class _StageTimer:
    """Marks each stage as a profiler range ("msecnet.stage.NAME", which a profile sums per stage) and,
    given a dict, accumulates seconds per stage into it, synchronising the device so each stage's
    work is counted where it ran."""

    def __init__(self, timings, device):
        self.timings, self.device = timings, device

    @contextlib.contextmanager
    def __call__(self, name):
        with torch.profiler.record_function(STAGE_PREFIX + name):
            if self.timings is None:
                yield
                return
            self._sync()
            start = time.perf_counter()
            yield
            self._sync()
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

"""Full-cloud normal estimation with MSECNet (MSECNET.md §5): cover the cloud with 700-point patches,
run the model on batches of patches, rotate the predictions back and merge them per point.

Everything after loading runs on one device; memory is O(n) for the cloud plus O(batch_size) for the
patches in flight, so clouds of tens of millions of points stream through in batches."""
import collections
import contextlib
import time

import numpy as np
import torch

from ..ops import _backend
from ..patches import PATCH_SIZE, Patches, patches_of
from ..utils import progress as progress_bar
from . import graphs
from .cover import cover_passes
from .merge import MERGES, NormalMerger, merge_plan

PRECISIONS = {"fp32": None, "tf32": None, "bf16": torch.bfloat16, "fp16": torch.float16}
_SHOW_BAR_FROM = 1_000_000  # points; smaller clouds finish before a bar is worth drawing
_BATCHES_AHEAD = 4  # batches the host may queue ahead of the GPU: ~3 MB of patches each
# Patches merged at once (rounded up to whole batches): one merge plan (one host sync, a dozen waves of
# small kernels) per chunk rather than per batch; ~30 MB of rows and predictions at 700.
PATCH_CHUNK = 2048


def estimate_normals(points, model=None, device=None, precision="fp32", batch_size=128, merge="ema",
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
    batch_size: patches per forward pass (bounds GPU memory: ~1.5 GB at d_fused=1024 in fp32 for 128).
    merge: "ema" (the authors' sign-aligned moving average, default) or "mean" (the paper's
        sign-aligned mean).
    seed: seeds the cover's tie-breaker; a seed, precision and device give identical results.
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
    tensor, restore = _as_tensor(points)
    _check_points(tensor, patch_size)
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {sorted(PRECISIONS)}")
    if merge not in MERGES:
        raise ValueError(f"unknown merge {merge!r}; choose one of {sorted(MERGES)}")
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    if cover_candidates is not None and len(tuple(cover_candidates)) != 2:
        raise ValueError(f"cover_candidates must be a pair (first, max) of positive integers, got {cover_candidates!r}")
    device = _resolve_device(device, model, tensor)
    if PRECISIONS[precision] is not None and device.type != "cuda":
        raise ValueError(f"precision {precision!r} needs a CUDA device; on the CPU use fp32")
    if model is None:
        from ..pretrained import load_pretrained
        model = load_pretrained(device=device)
    model = model.to(device)
    stage = _StageTimer(timings, device)
    xyz = centred(tensor, device)
    forward = _BatchForward(model, precision, device, batch_size, patch_size, cuda_graphs, compile)
    if progress is None:  # None lets the bar decide by whether stderr is a terminal
        hide = True if xyz.shape[0] < _SHOW_BAR_FROM else None
    else:
        hide = not progress
    was_training = model.training
    model.eval()
    try:
        with torch.inference_mode(), _tf32(False), progress_bar(  # patches, rotations and merge in strict fp32
                total=xyz.shape[0], desc="msecnet", unit="pt", disable=hide) as bar:
            passes = cover_passes(xyz, patch_size, seed, *(cover_candidates or ()))
            normals = _cover_and_merge(xyz, passes, forward, NormalMerger(xyz.shape[0], device, merge), stage, bar)
    finally:
        model.train(was_training)
    if oriented:
        from ..surface.orient import orient_normals
        normals = orient_normals(tensor, normals, viewpoint=viewpoint)
    return restore(normals)


def _cover_and_merge(xyz, passes, forward, merger, stage, bar):
    """The cover's passes feed a queue of patches in cover order; each full batch (and at the end the
    rest) goes through the network as soon as it is filled, so the network runs while later passes
    are still choosing their centres. Predictions are merged a chunk of about PATCH_CHUNK patches at
    a time (one merge plan, one host sync, per chunk). Returns the merged unit normals."""
    streams = _Streams(xyz.device)
    queue, queued, shown = [], 0, 0  # Patches waiting for a batch; patches so far; points covered shown
    rows, predictions = [], []  # of the chunk's batches that ran, waiting for the merge
    batch_size = forward.batch_size
    for step in _timed(passes, streams, stage):
        with streams.cover(), stage("patches"):
            queue.append(patches_of(xyz, step.idx, step.dist2))
        queued += len(step.centers)
        bar.update(step.covered - shown)
        shown = step.covered
        while queue and (step.done or sum(map(len, queue)) >= batch_size):
            with streams.cover(), stage("patches"):
                batch = _take(queue, batch_size)
            streams.hand_over(batch.xyz, batch.rotation)
            with stage("forward"):
                predicted = forward(batch.xyz, batches_known=-(-queued // batch_size))
            with stage("merge"):
                predictions.append(batch.from_frame(predicted.float()))
            rows.append(batch.idx)
            streams.throttle()
            if len(rows) * batch_size >= PATCH_CHUNK or (step.done and not queue):
                with streams.cover(), stage("merge"):
                    plan = merge_plan(torch.cat(rows))  # needs only the rows: made on the cover's stream
                streams.hand_over(plan.rows, plan.entries, plan.wave_rows)
                with stage("merge"):
                    merger.apply(plan, torch.cat(predictions))
                rows, predictions = [], []
    streams.finish()
    return merger.result()


def _timed(passes, streams, stage):
    """The cover's passes, each computed on the cover's stream inside the "cover" stage."""
    while True:
        with streams.cover(), stage("cover"):
            step = next(passes, None)
        if step is None:
            return
        yield step


def _take(queue, n):
    """The first n queued patches (fewer if the queue holds fewer), removed from the queue."""
    taken = []
    while queue and n:
        head = queue[0]
        if len(head) <= n:
            taken.append(queue.pop(0))
        else:
            taken.append(head[:n])
            queue[0] = head[n:]
        n -= len(taken[-1])
    return Patches.cat(taken)


class _Streams:
    """On CUDA the cover and the patch building run on a high-priority stream of their own while the
    caller's stream runs the network and the merge: the cover's host syncs then wait for the cover's
    work alone, and its small kernels get the SMs as soon as they are queued, between the network's.
    The host runs at most _BATCHES_AHEAD batches ahead of the GPU (bounded memory on huge clouds).
    On the CPU everything runs in order and this does nothing."""

    def __init__(self, device):
        self.cuda = device.type == "cuda"
        self.in_flight = collections.deque()
        if self.cuda:
            self.main = torch.cuda.current_stream(device)
            self.side = torch.cuda.Stream(device, priority=-1)
            self.side.wait_stream(self.main)  # the points were prepared on the caller's stream

    def cover(self):
        return torch.cuda.stream(self.side) if self.cuda else contextlib.nullcontext()

    def hand_over(self, *tensors):
        """The caller's stream waits for the cover's work so far and keeps `tensors` (made on the
        cover's stream) from being reused until it has read them."""
        if self.cuda:
            self.main.wait_stream(self.side)
            for t in tensors:
                t.record_stream(self.main)

    def throttle(self):
        if self.cuda:
            self.in_flight.append(self.main.record_event())
            if len(self.in_flight) > _BATCHES_AHEAD:
                self.in_flight.popleft().synchronize()

    def finish(self):
        if self.cuda:
            self.main.wait_stream(self.side)


def centred(points, device):
    """float32 points on `device`, shifted so their bounding box is centred on the origin. The shift
    is done in float64 so float32 stays precise for far-from-origin scans (e.g. UTM coordinates);
    patches are translation invariant, so normals do not change."""
    xyz = torch.as_tensor(points).to(device=device, dtype=torch.float64)
    return (xyz - (xyz.amin(0) + xyz.amax(0)) / 2).float()


def _as_tensor(points):
    """(float tensor on the caller's device, function turning float32 normals into the caller's type)."""
    if isinstance(points, torch.Tensor):
        if points.is_complex() or points.dtype == torch.bool:
            raise TypeError(f"points must hold real coordinates, got dtype {points.dtype}")
        out_dtype = points.dtype if points.is_floating_point() else torch.float32
        device = points.device
        return points.detach(), lambda n: _unit(n.to(device=device, dtype=out_dtype))
    array = np.asarray(points)
    if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
        raise TypeError(f"points must be a numeric (n, 3) array or tensor, got dtype {array.dtype}")
    out_dtype = torch.float64 if array.dtype == np.float64 else torch.float32
    return (torch.from_numpy(np.ascontiguousarray(array, dtype=np.float64)),
            lambda n: _unit(n.to(dtype=out_dtype)).cpu().numpy())


def _unit(normals):
    """Renormalised in the caller's dtype, so float64 callers get unit length to float64 precision."""
    return torch.nn.functional.normalize(normals, dim=1)


def _check_points(points, patch_size):
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {tuple(points.shape)}")
    bad = (~torch.isfinite(points)).any(1).nonzero().reshape(-1)
    if bad.numel():
        shown = ", ".join(str(r) for r in bad[:10].tolist()) + (", ..." if bad.numel() > 10 else "")
        raise ValueError(f"points has NaN or Inf coordinates in {bad.numel()} rows ({shown}); "
                         "remove or repair those rows first")
    if points.shape[0] < patch_size:
        raise ValueError(f"the cloud has {points.shape[0]} points but MSECNet needs at least {patch_size} "
                         f"(one patch); use a classical estimator for tiny clouds (msecnet predict "
                         f"--method pca) or a denser sampling")


def _resolve_device(device, model, points):
    if device is not None:
        device = torch.device(device)
    elif model is not None:
        device = next(model.parameters()).device
    elif points.is_cuda:
        device = points.device
    else:
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' was asked for but this torch has no usable CUDA device; use --device cpu")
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
    references read offsets back to the host, which a capture forbids) once a run is known to take
    at least 3 batches: each graph size is first run eagerly as the warm-up (and the compilation),
    then captured; recorded graphs are reused by later calls. A shorter last batch gets a graph of its
    own size only from the second time that size is asked for (a one-off cloud would pay a capture
    it never replays); until then it replays the full-batch graph, padded."""

    def __init__(self, model, precision, device, batch_size, patch_size, cuda_graphs, compile):
        self.model, self.precision, self.device, self.batch_size = model, precision, device, batch_size
        self.compile, self.cuda_graphs = compile, cuda_graphs
        self.net = torch.compile(model, dynamic=False) if compile else model
        self.config = (patch_size, precision, device, compile)  # with the size, what a graph is keyed on
        self.usable = cuda_graphs is not False and device.type == "cuda" and _backend.native()
        self.record = self.usable and bool(cuda_graphs)  # `batches_known` may switch it on
        self.failed = False  # a capture failed (and warned): no further attempts in this call
        self.graphs = {}  # graph size -> the recorded graph, for this call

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
            graph = graphs.cached(self.model, size, *self.config)
        if graph is not None:
            self.graphs[size] = graph
        return graph

    def __call__(self, xyz, batches_known=0):
        """The network's output for xyz (P <= batch_size, patch_size, 3); `batches_known`: how many
        batches this run is known to have so far (what decides recording when cuda_graphs is None)."""
        if not self.usable:
            return self.eager(xyz)
        if self.cuda_graphs is None and batches_known >= 3 and not self.failed:
            self.record = True
        size = self.graph_size(xyz.shape[0])
        graph = self._graph(size)
        if graph is None and size < self.batch_size and not (
                self.record and graphs.asked_before(self.model, size, *self.config)):
            size = self.batch_size
            graph = self._graph(size)
        if graph is not None:
            return graph(xyz)
        if not self.record:
            return self.eager(xyz)
        raw = self.eager(graphs.pad(xyz, size))[:xyz.shape[0]]  # the warm-up, at the graph's size
        graph = graphs.capture(self.model, self.eager, size, *self.config)
        if graph is None:
            self.record, self.failed = False, True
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

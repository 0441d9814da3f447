"""CUDA graphs of the model's forward pass for full-cloud inference.

A forward pass over a batch of patches launches about a thousand small kernels; in eager mode the
CPU spends more time launching them than the GPU spends running them at d_fused = 256. Recording
the pass once as a CUDA graph and replaying it for every later batch removes that cost. It computes
the same function: in eval mode every patch is computed on its own (BatchNorm uses its running
statistics), so padding a shorter last batch with copies of a real patch leaves the real outputs
alone; a last batch size seen again replays a smaller graph (a multiple of a quarter batch)
rather than a full one. The results equal the eager ones up to rounding, not bit for bit (cuBLAS may pick other
kernels inside a capture and for the padded batch), and replays are deterministic. It needs ops
that never wait for the device, which is why the model's neighbourhoods use `knn_batched`. The
graph reads the eval-mode weights the layers keep (BatchNorms folded in, `layers.eval_weights`), so
the cache keys on where the parameters and buffers live and on their version counters: weights
changed in place, a model moved or re-created all get a new capture. Writes through `.data` bypass
version counters: after those, call `msecnet.model.layers.drop_eval_weights(model)` and `clear_cache()`.
"""
import warnings
import weakref
from collections import OrderedDict

import torch

from ..model.layers import kept_eval_weights

# Captures kept, least recently used dropped first: e.g. a full-batch and a last-batch graph for two
# models, or one model's full-batch graph and three last-batch sizes (a suite of clouds of different
# sizes). Each holds its batch's activations in its own memory pool; a quarter-batch graph about a
# quarter of a full one's.
_CACHE_SIZE = 4
_cache = OrderedDict()
_ASKED_SIZE = 64
_asked = OrderedDict()  # configurations asked for, for `asked_before`


class GraphedForward:
    """`forward(xyz)` (the network `model`, maybe compiled) for xyz (P <= batch_size, patch_size, 3),
    recorded once and replayed."""

    def __init__(self, model, forward, batch_size, patch_size, device):
        self.model = weakref.ref(model)
        self.input = torch.zeros(batch_size, patch_size, 3, device=device)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.output = forward(self.input)
        self.weights = kept_eval_weights(model)  # what the graph reads: alive as long as it is

    def __call__(self, xyz):
        self.input.copy_(pad(xyz, self.input.shape[0]))
        self.graph.replay()
        return self.output[:xyz.shape[0]]


def pad(xyz, size):
    """The batch xyz (P <= size, ...) padded to `size` patches with copies of its first, as a graph of
    that size runs it: in eval mode the padded rows' outputs are dropped and change nothing else."""
    if xyz.shape[0] == size:
        return xyz
    return torch.cat([xyz, xyz[:1].expand(size - xyz.shape[0], *xyz.shape[1:])])


def identity(model, tensors=None):
    """What a capture of `model` depends on: the model object, where its parameters and buffers live
    and their version counters (a few hundred tensors: callers that ask several times in a row pass
    it in). tensors: `model_tensors(model.modules())`, when the caller has it."""
    tensors = model_tensors(model.modules()) if tensors is None else tensors
    return id(model), tuple((t.data_ptr(), t._version) for t in tensors)


def model_tensors(modules):
    """The parameters and buffers of `modules`, each module's own, in one pass over them: a quarter of
    the host time of model.parameters() and model.buffers() (0.2 against 0.8 ms for MSECNet on a
    2-core CPU), which walk the module tree twice, and inference pays it on every call."""
    return [t for module in modules for t in (*module._parameters.values(), *module._buffers.values())
            if t is not None]


def _key(model, batch_size, patch_size, precision, device, compiled, model_identity):
    return *(model_identity or identity(model)), batch_size, patch_size, precision, str(device), compiled


def cached(model, batch_size, patch_size, precision, device, compiled, model_identity=None):
    """The capture for this configuration if one was made before, else None."""
    key = _key(model, batch_size, patch_size, precision, device, compiled, model_identity)
    entry = _cache.get(key)
    if entry is None or entry.model() is not model:
        return None
    _cache.move_to_end(key)
    return entry


def capture(model, forward, batch_size, patch_size, precision, device, compiled, model_identity=None):
    """Record a graph (the caller has run one eager batch as the warm-up); None if this model or
    build cannot be captured, after a warning, so inference goes on eagerly."""
    try:
        entry = GraphedForward(model, forward, batch_size, patch_size, device)
    except RuntimeError as exc:
        warnings.warn(f"msecnet: CUDA graph capture failed, running the forward eagerly ({exc})", RuntimeWarning)
        return None
    _cache[_key(model, batch_size, patch_size, precision, device, compiled, model_identity)] = entry
    while len(_cache) > _CACHE_SIZE:
        _cache.popitem(last=False)
    return entry


def asked_before(model, batch_size, patch_size, precision, device, compiled, model_identity=None):
    """Whether a graph of this configuration was asked for before (by an earlier call of this);
    notes the request. Remembers the last _ASKED_SIZE configurations."""
    key = _key(model, batch_size, patch_size, precision, device, compiled, model_identity)
    seen = key in _asked
    _asked[key] = True
    _asked.move_to_end(key)
    while len(_asked) > _ASKED_SIZE:
        _asked.popitem(last=False)
    return seen


def clear_cache():
    """Drop every recorded graph and the GPU memory it holds, and forget earlier requests."""
    _cache.clear()
    _asked.clear()

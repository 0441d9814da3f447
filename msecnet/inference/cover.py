"""The potential-based patch cover of full-cloud inference (MSECNET.md §5.1-5.2).

Definition (`cover_reference`, one centre at a time):
  every point gets a potential drawn from U(0, 1e-3) (the seeded tie-breaker); until every point lies
  in a patch: c = argmin potential (ties to the lowest index); patch = the k-NN of c (centre first,
  as `extract_patches` builds it); mark its k points covered; add (1 - d²/d²_max)² to the potential
  of its nearest 70 % (d²_max over those).

Potentials are int64 fixed point (1 = 2**32): integer addition is associative, so adding the
increments of several patches in any order (or with atomics on the GPU) gives bit-identical
potentials, which is what lets `patch_cover` batch centres and still equal the reference exactly.

Why `patch_cover` (many centres per pass) picks the same centres. Sort the points by
(potential, index) and take the first m as candidates; b = the first point after them. Every other
non-candidate has a larger key than b, and keys only grow, so as long as the smallest candidate key
(after the increments of the centres picked so far) is below b's key, that candidate is the
reference's next argmin. The pass therefore replays the reference's steps on the m candidates alone:
one batched kNN gives every candidate's patch, an m x m table holds what each candidate adds to the
others, and the replay (a few hundred integer steps, `replay`, on the points' device) picks centres
until the next one would not beat b. It stops early where the reference stops, at the first centre
after which every point is covered. One host sync per pass (how many picks, and where the cover is
complete); 3 passes for 100 000 points with the default candidate counts.
"""
import torch

from ..ops import _backend, _checks
from ..ops._lib import ops, register_fake
from ..patches import PATCH_SIZE, neighbourhoods

POTENTIAL_ONE = 1 << 32          # fixed-point scale of the potential
TIE_BREAK_RANGE = 1e-3           # initial potentials ~ U(0, 1e-3)
INNER_FRACTION_TENTHS = 7        # the nearest 70 % of a patch update their potential


def inner_size(patch_size):
    """How many of a patch's nearest points get a potential increment (490 for 700)."""
    return max(1, patch_size * INNER_FRACTION_TENTHS // 10)


def initial_potential(num_points, seed, device):
    """The seeded tie-breaker, drawn on the CPU so a seed gives the same potentials on every device.
    The last draw of up to _KEPT_DRAW points is kept for later calls with its seed: the CPU generator's
    first n of a longer draw are its draw of n (tested), so a cloud no larger than the last one takes
    a copy of a slice rather than a new draw (~1 ms of CPU for 100 000 points, with the GPU waiting)."""
    # torch's CPU generator keeps 32 bits of a seed: 2**32 and -1 would repeat the covers of 0 and 2**32 - 1
    if not _checks.is_integer(seed) or not 0 <= seed < 2 ** 32:
        raise ValueError(f"seed must be an integer in [0, 2**32) (it seeds the patch cover's tie-breaker), "
                         f"got {seed!r}")
    seed = int(seed)
    kept = _kept_draws.get(seed)
    if kept is None or kept.numel() < num_points:
        gen = torch.Generator().manual_seed(seed)
        u = torch.rand(num_points, generator=gen, dtype=torch.float64)
        kept = (u * (TIE_BREAK_RANGE * POTENTIAL_ONE)).round().long()
        if num_points <= _KEPT_DRAW:
            _kept_draws.clear()  # one seed's draw at a time
            _kept_draws[seed] = kept
    return kept[:num_points].to(device, copy=True)  # a copy: the cover adds to it in place


_KEPT_DRAW = 1 << 20  # points (8 MB of int64)
_kept_draws = {}  # seed -> its last fixed-point draw, for initial_potential


def potential_increments(dist2, inner):
    """Fixed-point (1 - d²/d²_max)² for the inner columns of each patch; the centre gets exactly 1."""
    d2 = dist2[:, :inner].double()
    d2_max = d2[:, -1:].clamp_min(torch.finfo(torch.float64).tiny)  # all-duplicate patch: every weight 1
    w = (1.0 - d2 / d2_max).clamp_min(0.0).square()
    return (w * POTENTIAL_ONE).round().long()


def _check(points, patch_size):
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be a tensor of shape (n, 3), got {getattr(points, 'shape', type(points))}")
    _checks.check_integer("patch_size", patch_size)
    if points.shape[0] < patch_size:
        raise ValueError(f"the cloud has {points.shape[0]} points but a patch needs {patch_size}")


def cover_reference(points, patch_size=PATCH_SIZE, seed=0):
    """The cover exactly as defined, one centre per step: int64 centre rows in selection order."""
    _check(points, patch_size)
    n, inner = points.shape[0], inner_size(patch_size)
    potential = initial_potential(n, seed, points.device)
    covered = torch.zeros(n, dtype=torch.bool, device=points.device)
    centers = []
    while not bool(covered.all()):
        c = potential.argmin().view(1)  # first minimum: ties go to the lowest index
        idx, dist2 = neighbourhoods(points, c, patch_size)
        covered[idx[0]] = True
        potential.index_add_(0, idx[0, :inner], potential_increments(dist2, inner)[0])
        centers.append(c)
    return torch.cat(centers)


def patch_cover(points, patch_size=PATCH_SIZE, seed=0, first_candidates=512, max_candidates=1024):
    """The same cover as `cover_reference`, many centres per pass (see the module docstring).
    Returns int64 centre rows in selection order, on the points' device. The candidate counts (the
    first pass's, and the cap of later ones, which take twice what the pass before accepted) trade
    passes against the size of each pass's kNN and table; any values give the same cover."""
    return torch.cat([centres for centres, _, _ in cover_passes(points, patch_size, seed, first_candidates,
                                                               max_candidates)])


def cover_passes(points, patch_size=PATCH_SIZE, seed=0, first_candidates=512, max_candidates=1024):
    """`patch_cover` pass by pass: yields (centres, idx, dist2) of each pass's picks, in selection
    order, with their patches' neighbourhoods as `neighbourhoods` gives them (idx (P, k) int64 rows,
    centre first; dist2 (P, k) ascending), so patches can be built without another search."""
    _check(points, patch_size)
    _checks.check_integer("first_candidates", first_candidates)
    _checks.check_integer("max_candidates", max_candidates)
    n, inner = points.shape[0], inner_size(patch_size)
    device = points.device
    potential = initial_potential(n, seed, device)
    covered = torch.zeros(n, dtype=torch.bool, device=device)
    slot = torch.full((n,), -1, dtype=torch.int64, device=device)  # a row's place among the candidates
    candidates = first_candidates
    while True:
        order = torch.sort(potential, stable=True).indices  # (potential, index) order
        m = min(candidates, n)
        cand = order[:m]
        idx, dist2 = neighbourhoods(points, cand, patch_size)
        increments = potential_increments(dist2, inner)
        # increments[s, j]: what choosing candidate s adds to candidate j (a point is once per patch).
        # Points that are not candidates land in a spare column m, cut off after: a boolean mask
        # would cost a host sync.
        slot[cand] = torch.arange(m, device=device)
        hit = slot[idx[:, :inner]]
        slot[cand] = -1
        among = torch.zeros(m, m + 1, dtype=torch.int64, device=device)
        among.scatter_(1, torch.where(hit >= 0, hit, m), increments)
        among = among[:, :m]
        if m < n:  # the first non-candidate bounds what the replay can be sure of
            bound = torch.stack([potential[order[m]], order[m]])
        else:
            bound = torch.full((2,), -1, dtype=torch.int64, device=device)
        picks, count = replay(potential[cand], cand, bound, among)  # picks: m slots, -1 after `count`
        # the reference stops as soon as every point is covered: cut the picks there
        never = torch.iinfo(torch.int64).max
        rank = torch.where(picks >= 0, torch.arange(m, device=device), never)
        first_cover = torch.full((n,), never, dtype=torch.int64, device=device)
        first_cover.scatter_reduce_(0, idx[picks.clamp_min(0)].reshape(-1), rank.repeat_interleave(patch_size), "amin")
        last_needed = torch.where(covered, -1, first_cover).max()
        count, last_needed = torch.stack([count[0], last_needed]).tolist()  # the pass's one sync
        done = last_needed < count
        picks = picks[:last_needed + 1] if done else picks[:count]
        covered[idx[picks].reshape(-1)] = True
        potential.index_add_(0, idx[picks, :inner].reshape(-1), increments[picks].reshape(-1))
        yield cand[picks], idx[picks], dist2[picks]
        if done:
            return
        candidates = min(max(2 * picks.numel(), 32), max_candidates)


def replay(potential, rows, bound, among):
    """Run the reference's steps on the candidates alone (int64 tensors of one device): each step
    picks the candidate with the smallest (potential, row) and adds its increments `among[pick]` to
    the others; a pick is certain only while it beats `bound` = (potential, row) of the first point
    that is not a candidate (every non-candidate has a larger key, and keys only grow; (-1, -1): no
    bound). Returns (picks, count): the m candidate slots' picks in order, -1 after the first `count`,
    and count (1,). The compiled op (csrc/cpu/cover.cpp, csrc/cuda/cover.cu) or, on the reference
    backend, `replay_reference`."""
    if not _backend.native():
        return replay_reference(potential, rows, bound, among)
    return ops().cover_replay(potential.contiguous(), rows.contiguous(), bound.contiguous(), among)


@register_fake("cover_replay")
def _replay_fake(potential, rows, bound, among):
    return potential.new_empty(potential.shape), potential.new_empty((1,))


def replay_reference(potential, rows, bound, among):
    """`replay` in numpy on the host, one step at a time."""
    device = potential.device
    potential, rows, among = potential.cpu().numpy().copy(), rows.cpu().numpy(), among.cpu().numpy()
    bound_potential, bound_row = (int(v) for v in bound)
    picks = []
    while len(picks) < len(rows):  # bounds the loop when every point is a candidate (no bound)
        low = potential.min()
        tied = (potential == low).nonzero()[0]
        j = int(tied[rows[tied].argmin()])
        if bound_row >= 0 and (low, rows[j]) > (bound_potential, bound_row):
            break
        picks.append(j)
        potential += among[j]
    padded = torch.full((len(rows),), -1, dtype=torch.int64)
    padded[:len(picks)] = torch.tensor(picks, dtype=torch.int64)
    return padded.to(device), torch.tensor([len(picks)], device=device)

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
others (`table`), and the replay (a few hundred integer steps, `replay`, on the points' device) picks
centres until the next one would not beat b; `commit` applies the picks. Each of the three is one
compiled op: as tensor ops they were ~50 of the pass's ~75 launches, whose host time the GPU waited
for. It stops early where the reference stops, at the first centre after which every point is
covered. One host sync per pass (how many picks, and where the cover is complete); 3 passes for
100 000 points with the default candidate counts.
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
    candidates = first_candidates
    while True:
        order = torch.sort(potential, stable=True).indices  # (potential, index) order
        m = min(candidates, n)
        cand = order[:m]
        idx, dist2 = neighbourhoods(points, cand, patch_size)
        increments, among = table(idx, dist2, cand, n, inner)
        if m < n:  # the first non-candidate bounds what the replay can be sure of (slices: no host sync)
            first_out = order[m:m + 1]
            bound = torch.cat([potential[first_out], first_out])
        else:
            bound = torch.full((2,), -1, dtype=torch.int64, device=device)
        picks, count = replay(potential[cand], cand, bound, among)  # picks: m slots, -1 after `count`
        taken, done = commit(picks, count, idx, increments, covered, potential).tolist()  # the pass's one sync
        picks = picks[:taken]
        yield cand[picks], idx[picks], dist2[picks]
        if done:
            return
        candidates = min(max(2 * taken, 32), max_candidates)


def table(idx, dist2, rows, num_points, inner):
    """A pass's candidate table (int64 tensors of one device): the increments (m, inner) of the m
    candidates' patches (`potential_increments`) and among (m, m), among[s, j] = what choosing
    candidate s adds to candidate j (a point is once per patch). idx (m, k) are the candidates'
    neighbourhoods (centre first), dist2 (m, k) their squared distances, rows (m,) the candidates'
    distinct rows of the cloud of `num_points`. The compiled op (csrc/{cpu,cuda}/cover*) or, on the
    reference backend, `table_reference`."""
    if not _backend.native():
        return table_reference(idx, dist2, rows, num_points, inner)
    return ops().cover_table(idx.contiguous(), dist2.contiguous(), rows.contiguous(), num_points, inner)


@register_fake("cover_table")
def _table_fake(idx, dist2, rows, num_points, inner):
    return idx.new_empty((idx.shape[0], inner)), idx.new_empty((idx.shape[0], idx.shape[0]))


def table_reference(idx, dist2, rows, num_points, inner):
    """`table` in tensor ops."""
    m = rows.numel()
    increments = potential_increments(dist2, inner)
    slot = torch.full((num_points,), -1, dtype=torch.int64, device=idx.device)  # a row's place among the candidates
    slot[rows] = torch.arange(m, device=idx.device)
    hit = slot[idx[:, :inner]]
    # points that are not candidates land in a spare column m, cut off after
    among = torch.zeros(m, m + 1, dtype=torch.int64, device=idx.device)
    among.scatter_(1, torch.where(hit >= 0, hit, m), increments)
    return increments, among[:, :m]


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


def commit(picks, count, idx, increments, covered, potential):
    """Commit a replay's picks: the cover keeps picks[:taken], all `count` of them, or fewer where the
    reference stops sooner (at the first pick after which every point is covered: done). Marks their
    patches in `covered` (n,) bool and adds their increments to `potential` (n,) int64, in place.
    Returns (taken, done) as a (2,) int64 tensor on the device. The compiled op or `commit_reference`."""
    if not _backend.native():
        return commit_reference(picks, count, idx, increments, covered, potential)
    return ops().cover_commit(picks, count, idx.contiguous(), increments.contiguous(), covered, potential)


@register_fake("cover_commit")
def _commit_fake(picks, count, idx, increments, covered, potential):
    return picks.new_empty((2,))


def commit_reference(picks, count, idx, increments, covered, potential):
    """`commit` in tensor ops."""
    m, k = idx.shape
    device = idx.device
    never = torch.iinfo(torch.int64).max
    slots = torch.arange(m, device=device)
    count = count.clamp(0, m)  # as the kernels read it
    rank = torch.where(slots < count, slots, never)  # the picks' order; unused slots never cover anything
    first_cover = torch.full((covered.numel(),), never, dtype=torch.int64, device=device)
    first_cover.scatter_reduce_(0, idx[picks.clamp_min(0)].reshape(-1), rank.repeat_interleave(k), "amin")
    minus_one = torch.full((1,), -1, dtype=torch.int64, device=device)  # also the answer of an empty cloud
    last_needed = torch.cat([torch.where(covered, -1, first_cover), minus_one]).max()
    done = last_needed < count[0]
    taken = torch.where(done, last_needed + 1, count[0])
    kept = picks[slots < taken]
    covered[idx[kept].reshape(-1)] = True
    potential.index_add_(0, idx[kept, :increments.shape[1]].reshape(-1), increments[kept].reshape(-1))
    return torch.stack([taken, done.long()])

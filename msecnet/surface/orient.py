"""Consistent orientation of unoriented normals (Hoppe et al., SIGGRAPH 1992).

A normal estimator such as MSECNet gives each point a direction up to sign. Poisson reconstruction
needs the signs to agree, and to point outward. We build the symmetric kNN graph, weight each edge
by 1 - |n_i . n_j| (propagating across nearly parallel normals is safe, across a sharp turn is not),
take its minimum spanning forest, and propagate signs from one seed per connected component; the
seed is an extreme point of the component, whose outward direction is known. All steps are
vectorised: the propagation is a prefix product of per-edge signs along the tree, computed by
pointer jumping in O(n log depth).
"""
import warnings

import numpy as np
import torch
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree

from msecnet.inference.estimate import distinct_points, normalised
from msecnet.ops import knn

# Keeps every graph edge strictly positive: scipy's sparse graphs treat an explicit zero as "no edge".
_WEIGHT_FLOOR = 1e-6
# Components this small are fragments of a surface, not objects: each takes its sign from its own
# extreme point, which a fragment's few normals decide badly. Warn when they hold this share of points.
_FRAGMENT_POINTS, _FRAGMENT_SHARE = 100, 0.01


def orient_normals(points, normals, k=10, viewpoint=None, neighbors=None):
    """Flip the signs of `normals` (n, 3) so that they are consistent and point outward.

    points, normals: numpy arrays or torch tensors of shape (n, 3); the result has the type, dtype
    and device of `normals` and the same lengths (only signs change).
    k: neighbours per point in the propagation graph (more bridges gaps, fewer avoids shortcuts
    across thin parts).
    viewpoint: a scanner position (3,); when given, every normal is simply turned to face it, which
    is the right orientation for a single scan and needs no graph.
    neighbors: an optional precomputed (n, >=1) int array of kNN rows (-1 = none) to build the graph
    from instead of running kNN (e.g. the neighbourhoods of the normal estimation).
    Each connected component of the kNN graph is oriented on its own.
    """
    pts, unit = cloud_and_unit_normals(points, normals)
    if viewpoint is not None:
        signs = _signs_towards(pts, unit, viewpoint)
    else:
        # The kNN and the edge weights run in float32: on the cloud centred and scaled by a power of
        # two as for the estimate, so a georeferenced scan keeps its precision and units near 1e20
        # or 1e-30 do not overflow or underflow (neither changes the graph)
        xyz = normalised(pts, points.device if isinstance(points, torch.Tensor) else "cpu")
        if neighbors is None:
            neighbors = _knn_rows(xyz, k)
        signs = propagation_signs(xyz.cpu().numpy(), unit, _as_index(neighbors, len(pts)))
    return _flip(normals, signs)


def propagation_signs(points, unit_normals, neighbors):
    """+1/-1 per point from minimum-spanning-forest propagation over the kNN graph `neighbors`."""
    n = len(points)
    graph = _riemannian_graph(points, unit_normals, neighbors)
    forest = minimum_spanning_tree(graph)
    num_components, labels = connected_components(forest, directed=False)
    _warn_fragments(labels)
    seeds, seed_signs = _component_seeds(points, unit_normals, labels, num_components)

    # One virtual root joined to every seed turns the forest into a single tree, so one BFS and one
    # pointer-jumping pass orient all components at once.
    root = n
    forest = forest.tocoo()
    rows = np.concatenate([forest.row, np.full(num_components, root)])
    cols = np.concatenate([forest.col, seeds])
    tree = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n + 1, n + 1)).tocsr()
    _, parent = breadth_first_order(tree, root, directed=False, return_predecessors=True)
    parent[root] = root

    # Sign of each point relative to its parent; the seeds' signs are relative to the root.
    relative = np.ones(n + 1, dtype=np.int8)
    relative[:n] = _relative_signs(points, unit_normals, np.minimum(parent[:n], n - 1))
    relative[seeds] = seed_signs
    return _prefix_product_to_root(relative, parent)[:n]


def _certainties(dots, leave_i, leave_j):
    """How sure each test is of an edge's sign relation, given n_i . n_j and n_i . d, n_j . d (unit
    normals, d the unit edge): the dot product where the edge runs in both tangent planes, scaled down
    as it leaves them; the convexity test where it leaves both (across a convex edge both outward
    normals point away from the other point, across a concave one both towards it)."""
    abs_i, abs_j, parallel = np.abs(leave_i), np.abs(leave_j), np.abs(dots)
    # the convexity test only where the normals differ (a crease): between nearly parallel normals an
    # edge leaves the tangent planes through noise or near-duplicate points, not through the surface
    return parallel * (1 - (abs_i + abs_j) / 2), np.minimum(abs_i, abs_j) * (1 - parallel)


def _relative_signs(points, unit_normals, parent):
    """+1 where a point's normal agrees with its parent's, -1 where one of them must flip, by the more
    certain of the two tests (`_certainties`): the dot product on smooth parts, the convexity test
    across creases (a cube's faces, where the dot product is ~0)."""
    n_j = unit_normals[parent]
    d = np.asarray(points[parent] - points, dtype=np.float64)  # integer coordinates too
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), np.finfo(np.float64).tiny)
    dots = np.einsum("ij,ij->i", unit_normals, n_j)
    leave_i, leave_j = np.einsum("ij,ij->i", unit_normals, d), np.einsum("ij,ij->i", n_j, d)
    by_dot, by_convexity = _certainties(dots, leave_i, leave_j)
    # consistent normals: n_i . d and n_j . d differ in sign
    return np.where(by_convexity > by_dot, np.where(leave_i * leave_j > 0, -1, 1),
                    np.where(dots < 0, -1, 1)).astype(np.int8)


def _warn_fragments(labels):
    limit = min(_FRAGMENT_POINTS, len(labels) // 2)  # a small cloud in one piece is no fragment
    sizes = np.bincount(labels)
    in_fragments = sizes[labels] < limit
    if in_fragments.mean() >= _FRAGMENT_SHARE:
        fragments = int((sizes < limit).sum())
        warnings.warn(f"the neighbour graph splits into {fragments} "
                      f"fragments of fewer than {limit} points, holding {in_fragments.mean():.0%} of "
                      "the points; each fragment is oriented on its own and may come out flipped: raise k "
                      "(10 joins most scans) or give a viewpoint", stacklevel=3)


def _riemannian_graph(points, unit_normals, neighbors):
    """kNN edges weighted 1 - (how sure the surer of `_certainties`' two tests is of their sign
    relation), so the tree propagates along sure edges: within smooth parts by the dot product, and
    across a crease where the edge leaves both tangent planes clearly, by the convexity test. An edge
    across a thin part (an ear, a finger) has antiparallel normals and runs along them, which the dot
    product's certainty discounts; but one that crosses a sharp-rimmed sheet (a 2 x 2 x 0.02 plate) at
    a slant still looks sure, and such plates come out half flipped, as they did before."""
    n, k = neighbors.shape
    # Row-major (n, k) blocks: no gather for the point's own side, and the rows come out sorted, so
    # the CSR matrix is assembled directly instead of through a COO sort.
    own = np.concatenate([points, unit_normals], axis=1).astype(np.float32)
    other = own[np.maximum(neighbors, 0)]  # one gather of (point, normal) rows: random access is the cost
    n_i, n_j = own[:, 3:], other[..., 3:]
    edge = other[..., :3] - own[:, None, :3]
    length = np.maximum(np.sqrt(np.einsum("ikc,ikc->ik", edge, edge)), np.finfo(np.float32).tiny)
    by_dot, by_convexity = _certainties(np.einsum("ic,ikc->ik", n_i, n_j), np.einsum("ic,ikc->ik", n_i, edge) / length,
                                        np.einsum("ikc,ikc->ik", n_j, edge) / length)
    # the tree takes the edges whose sign relation is surest
    weights = np.maximum(1.0 - np.maximum(by_dot, by_convexity), 0.0) + _WEIGHT_FLOOR
    keep = (neighbors >= 0) & (neighbors != np.arange(n)[:, None])
    indptr = np.concatenate([[0], np.cumsum(keep.sum(1))])
    # Kruskal sees (i, j) and (j, i) as the same undirected edge with the same weight.
    return csr_matrix((weights[keep].astype(np.float64), neighbors[keep], indptr), shape=(n, n))


def _component_seeds(points, unit_normals, labels, num_components):
    """Per component, the axis-extreme point whose normal is most aligned with that axis, and the
    sign that makes its normal point outward (away from the component along the axis)."""
    best_score = np.full(num_components, -1.0)
    seeds = np.zeros(num_components, dtype=np.int64)
    signs = np.ones(num_components, dtype=np.int8)
    for axis in range(3):
        order = np.lexsort((points[:, axis], labels))  # grouped by component, ascending along axis
        ends = np.flatnonzero(np.diff(labels[order], append=num_components))
        starts = np.concatenate([[0], ends[:-1] + 1])
        for extreme, outward in ((order[starts], -1.0), (order[ends], 1.0)):
            component_normal = unit_normals[extreme, axis]
            score = np.abs(component_normal)
            better = score > best_score
            best_score[better] = score[better]
            seeds[better] = extreme[better]
            signs[better] = np.where(component_normal[better] * outward < 0, -1, 1)
    return seeds, signs


def _prefix_product_to_root(relative, parent):
    """signs[i] = product of relative[] over the path from i up to the root (parent[root] = root)."""
    signs = relative.copy()
    jump = parent.copy()
    root = np.flatnonzero(parent == np.arange(len(parent)))
    signs[root] = 1
    while True:
        done = jump == jump[jump]
        if done.all():
            break
        signs = signs * signs[jump]
        jump = jump[jump]
    return signs


def _signs_towards(points, unit_normals, viewpoint):
    view = np.asarray(viewpoint.detach().cpu() if isinstance(viewpoint, torch.Tensor) else viewpoint,
                      dtype=np.float64).reshape(-1)
    if view.shape != (3,) or not np.isfinite(view).all():
        raise ValueError(f"viewpoint must be 3 finite coordinates, got {viewpoint!r}")
    facing = np.einsum("ij,ij->i", unit_normals, view[None, :] - points)
    return np.where(facing < 0, -1, 1).astype(np.int8)


def _knn_rows(query, k):
    """kNN rows over the distinct positions of `query`, as the rows of their first copies: kNN over
    every row would give a point stored more than k times only its own copies, a component of its
    own and a sign of its own. Each row holds the point's first copy (distance 0), linking the copies."""
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    distinct, copy_of, first_rows = distinct_points(query)
    m = distinct.shape[0]
    offsets = torch.tensor([m], dtype=torch.int32, device=query.device)
    idx, _ = knn(distinct, offsets, distinct, offsets, min(int(k) + 1, m))  # +1: the point itself
    return first_rows[idx[copy_of]].cpu().numpy()


def cloud_and_unit_normals(points, normals):
    """float64 (n, 3) points and their normals scaled to unit length, checked: equal shapes, finite,
    no zero-length normal (a zero vector has no orientation, and Poisson takes it as bad data)."""
    pts, nrm = _as_numpy("points", points), _as_numpy("normals", normals)
    if pts.shape != nrm.shape:
        raise ValueError(f"points {pts.shape} and normals {nrm.shape} must have the same shape (n, 3)")
    length = np.linalg.norm(nrm, axis=1)
    if np.any(length == 0):
        bad = np.flatnonzero(length == 0)[:5].tolist()
        raise ValueError(f"normals has zero-length rows (first: {bad}); a zero vector has no orientation")
    return pts, nrm / length[:, None]


def _as_numpy(name, array):
    if isinstance(array, torch.Tensor):
        array = array.detach().cpu().numpy()
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {array.shape}")
    if len(array) == 0:
        raise ValueError(f"{name} is empty; there is nothing to orient")
    if not np.isfinite(array).all():
        bad = np.flatnonzero(~np.isfinite(array).all(axis=1))[:5].tolist()
        raise ValueError(f"{name} contains NaN or Inf (first bad rows: {bad}); remove or repair those points first")
    return array


def _as_index(neighbors, n):
    idx = np.asarray(neighbors.cpu() if isinstance(neighbors, torch.Tensor) else neighbors)
    if idx.ndim != 2 or len(idx) != n or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"neighbors must be an integer array of shape ({n}, k), got {idx.dtype} {idx.shape}")
    if idx.size and (idx.min() < -1 or idx.max() >= n):
        raise ValueError(f"neighbors holds rows outside [-1, {n - 1}]")
    return idx.astype(np.int64, copy=False)


def _flip(normals, signs):
    if isinstance(normals, torch.Tensor):
        return normals * torch.from_numpy(signs).to(device=normals.device, dtype=normals.dtype)[:, None]
    normals = np.asarray(normals)
    return normals * signs.astype(normals.dtype)[:, None]

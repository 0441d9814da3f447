// The one place where the msecnet op schemas live. Kernels register per backend in
// csrc/cpu/*.cpp and csrc/cuda/*.cu (TORCH_LIBRARY_IMPL); fake kernels and autograd are
// registered from Python (msecnet/ops/).
//
// Packed layout shared by every op: points are rows of a (n, .) tensor; `offsets` is an int32
// tensor of cumulative segment ends with no leading zero (offsets[i] = end of segment i), the
// convention of pointops. Dense (B, N, .) batches are the special case offsets = N, 2N, ...
// Indices in and out are int64 rows of the packed tensor; -1 marks "no neighbour".
#include <Python.h>
#include <torch/library.h>

extern "C" {
// An importable module, so that `import msecnet._C` loads the library (and its registrations).
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(msecnet, m) {
  // ---- sampling and neighbours (csrc/{cpu,cuda}/fps*, knn*) ----
  // Farthest point sampling per segment; sample_offsets are cumulative sample counts, total_samples
  // = sample_offsets[-1] (passed so no device->host sync is needed); start is the per-segment
  // local index of the first sample. Returns (total_samples,) int64 global indices.
  m.def("fps(Tensor points, Tensor offsets, Tensor sample_offsets, int total_samples, int start) -> Tensor");
  // k nearest ref rows of every query row within the same segment, ascending squared distance,
  // ties to the lowest index. Returns (idx (m, k) int64, dist2 (m, k)); slots past a short
  // segment hold idx -1 and dist2 +inf.
  m.def("knn(Tensor query, Tensor query_offsets, Tensor ref, Tensor ref_offsets, int k) -> (Tensor, Tensor)");
  // knn of B equal segments given as query (B, M, 3), ref (B, N, 3); idx are rows of ref.view(-1, 3),
  // as knn would return them. Planned from the sizes alone: no device->host sync on CUDA.
  m.def("knn_batched(Tensor query, Tensor ref, int k) -> (Tensor, Tensor)");

  // ---- feature gathers (csrc/{cpu,cuda}/interpolate*, aggregate*) ----
  // out[i] = sum_j weight[i, j] * feat[idx[i, j]]  (idx -1 contributes nothing)
  m.def("interpolate(Tensor feat, Tensor idx, Tensor weight) -> Tensor");
  // Adaptive Laplacian: out[i] = mean over valid j of relu(u[idx[i, j]] - u[i]); rows of idx = rows of u.
  // With count_larger (k <= 255) also larger[i, c] = #valid j with u[idx[i, j], c] > u[i, c], uint8 (n, C),
  // what the backward needs of the forward's neighbours (else larger is (0, C)).
  m.def("edge_relu_mean(Tensor u, Tensor idx, bool count_larger=False) -> (Tensor, Tensor)");
  // out[i] = max over valid j of x[idx[i, j]] (0 when none), plus the argmax row (-1 when none).
  m.def("gather_max(Tensor x, Tensor idx) -> (Tensor, Tensor)");
  // Hoisted first layer of a PN-conv: out[i, j] = g[idx[i, j]] + offset[i, j] @ weight.T
  // (g = W_f x computed once per point; weight = W_o, (C, 3)), through relu when `relu` (the
  // eval-mode layer, whose BatchNorm is folded in: one pass over the (m, k, C) rows less). Returns (m, k, C).
  m.def("gather_offset_linear(Tensor g, Tensor idx, Tensor offset, Tensor weight, bool relu=False) -> Tensor");
  // The pooling of a PN-conv over rows it built densely: out[i] = max over j of x[i, j] for x (m, k, C),
  // k >= 1, NaN propagating, through relu when `relu`. Reads x once with no argmax kept (the backward
  // finds the first maximal slot again, Python side). Returns (m, C).
  m.def("neighbour_max(Tensor x, bool relu=False) -> Tensor");

  // ---- one pass of the full-cloud patch cover (csrc/{cpu,cuda}/cover*; msecnet/inference/cover.py) ----
  // The pass's table, for m candidate rows (of a cloud of num_points) with their k-NN idx (m, k),
  // centre first, and dist2 (m, k) ascending: increments (m, inner) int64, the fixed-point
  // round(2**32 (1 - d²/d²_max)²) of each patch's nearest `inner` points (d²_max = the inner-th
  // distance; the centre gets exactly 2**32), and among (m, m) int64, among[s, j] = what choosing
  // candidate s adds to candidate j (0 where rows[j] is not among s's inner points).
  m.def("cover_table(Tensor idx, Tensor dist2, Tensor rows, int num_points, int inner) -> (Tensor, Tensor)");
  // Picks candidate slots in the reference cover's order: the smallest (potential, row) each step,
  // adding among[pick] (m, m) to the potentials, while it beats bound = (potential, row) of the first
  // non-candidate ((-1, -1): no bound, at most m picks). int64 tensors on one device. Returns
  // (picks (m,): the slots in order, -1 after the last; count (1,): how many), fixed shapes, so
  // that on CUDA nothing waits for the device.
  m.def("cover_replay(Tensor potential, Tensor rows, Tensor bound, Tensor among) -> (Tensor, Tensor)");
  // Commits the picks of cover_replay: the cover keeps picks[:taken], taken = count, or fewer where the
  // cover is complete sooner (at the first pick after which every point lies in a patch: done = 1).
  // Marks their patches' points in covered (num_points,) bool and adds their increments (m, inner) to
  // potential (num_points,) int64, both in place; idx (m, k) as for cover_table. Returns (taken, done),
  // (2,) int64, on the device: the pass's one host sync reads it.
  m.def("cover_commit(Tensor picks, Tensor count, Tensor idx, Tensor increments, Tensor(a!) covered, "
        "Tensor(b!) potential) -> Tensor");

  // ---- the merge of full-cloud inference (csrc/{cpu,cuda}/merge*) ----
  // pred (n, 3) float32 with each point's entries folded in entry order: for every e with rows[e] = r,
  // pred[r] <- decay pred[r] + gain s vectors[e], s = -1 where <pred[r], vectors[e]> < 0, else +1.
  // rows (E,) int64 in [0, n), vectors (E, 3) float32. Returns the new pred.
  m.def("merge_fold(Tensor pred, Tensor rows, Tensor vectors, float decay, float gain) -> Tensor");

  // ---- backward passes (deterministic: no floating-point atomics) ----
  m.def("interpolate_backward(Tensor grad_out, Tensor feat, Tensor idx, Tensor weight) -> (Tensor, Tensor)");
  // larger as edge_relu_mean(u, idx, count_larger=True) returned it.
  m.def("edge_relu_mean_backward(Tensor grad_out, Tensor u, Tensor idx, Tensor larger) -> Tensor");
  // argmax and idx as gather_max(x, idx) took and returned them; num_rows = x.size(0).
  m.def("gather_max_backward(Tensor grad_out, Tensor argmax, Tensor idx, int num_rows) -> Tensor");
  m.def("gather_offset_linear_backward(Tensor grad_out, Tensor idx, Tensor offset, Tensor weight, int num_rows) -> (Tensor, Tensor, Tensor)");
}

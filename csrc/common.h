// Helpers shared by the CPU and CUDA kernels: argument checks with messages that say what to do,
// and the segment bookkeeping of the packed layout (offsets = cumulative ends, no leading zero).
#pragma once
#include <ATen/ATen.h>
#include <c10/macros/Macros.h>

#define MSECNET_CHECK(cond, ...) TORCH_CHECK(cond, "msecnet: ", __VA_ARGS__)

namespace msecnet {

inline void check_points(const at::Tensor& t, const char* name) {
  MSECNET_CHECK(t.dim() == 2 && t.size(1) == 3, name, " must have shape (n, 3), got ", t.sizes());
  MSECNET_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// Coordinates must be finite: the kernels would answer a NaN query with no neighbours, never pick a
// NaN point, and have FPS pick a NaN/Inf point for every later sample, all silently. Checked here on
// the CPU; on CUDA it would cost a device->host sync (the Python entry points check where they may).
inline void check_finite_points(const at::Tensor& t, const char* name) {
  if (!t.is_cpu() || t.numel() == 0 || at::isfinite(t).all().item<bool>()) return;
  const int64_t row = at::isfinite(t).all(-1).logical_not().nonzero().min().item<int64_t>();
  MSECNET_CHECK(false, name, " contains NaN or Inf coordinates (first bad row: ", row,
                "); remove or repair those points first");
}

inline void check_batched_points(const at::Tensor& t, const char* name) {
  MSECNET_CHECK(t.dim() == 3 && t.size(2) == 3, name, " must have shape (B, N, 3), got ", t.sizes());
  MSECNET_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// knn_batched's (B, M, 3) queries against (B, N, 3) refs, on either backend.
inline void check_batched_knn_clouds(const at::Tensor& query, const at::Tensor& ref) {
  check_batched_points(query, "query");
  check_batched_points(ref, "ref");
  MSECNET_CHECK(query.size(0) == ref.size(0), "query has batch ", query.size(0), " but ref has batch ", ref.size(0));
}

inline void check_offsets(const at::Tensor& t, const char* name, const at::Tensor& like) {
  MSECNET_CHECK(t.dim() == 1 && t.scalar_type() == at::kInt, name, " must be a 1-D int32 tensor of cumulative ends");
  MSECNET_CHECK(t.device() == like.device(), name, " is on ", t.device(), " but the data is on ", like.device());
  MSECNET_CHECK(t.is_contiguous(), name, " must be contiguous");
}

inline void check_index(const at::Tensor& idx, const at::Tensor& like) {
  MSECNET_CHECK(idx.dim() == 2 && idx.scalar_type() == at::kLong, "idx must be an (m, k) int64 tensor, got ",
                idx.scalar_type(), " ", idx.sizes());
  MSECNET_CHECK(idx.device() == like.device(), "idx is on ", idx.device(), " but the data is on ", like.device());
  MSECNET_CHECK(idx.is_contiguous(), "idx must be contiguous");
}

// Segment s spans [segment_begin(offsets, s), offsets[s]).
C10_HOST_DEVICE inline int64_t segment_begin(const int32_t* offsets, int64_t s) {
  return s == 0 ? 0 : offsets[s - 1];
}

// The segment holding row `row`: the first s with offsets[s] > row (binary search).
C10_HOST_DEVICE inline int64_t segment_of(const int32_t* offsets, int64_t num_segments, int64_t row) {
  int64_t lo = 0, hi = num_segments;
  while (lo < hi) {
    const int64_t mid = (lo + hi) / 2;
    if (offsets[mid] > row) hi = mid; else lo = mid + 1;
  }
  return lo;
}

// Squared distance written out term by term: CPU and CUDA (which must not contract it into FMAs,
// see __fmul_rn in the kernels) then produce the same bits, so ties break identically.
template <typename acc_t>
C10_HOST_DEVICE inline acc_t sq_dist_cpu(acc_t dx, acc_t dy, acc_t dz) {
  return dx * dx + dy * dy + dz * dz;
}

}  // namespace msecnet

// What the CPU and CUDA kernels of the full-cloud patch cover share (msecnet/inference/cover.py):
// argument checks and the potential increment, written once so both backends compute the same bits.
#pragma once
#include <ATen/ATen.h>
#include <c10/macros/Macros.h>

#include <cfloat>
#include <cmath>

#include "common.h"

namespace msecnet {

constexpr double kPotentialOne = 4294967296.0;  // 2**32: the fixed-point scale of the potentials

// round(2**32 (1 - d2 / d2_max)²) in float64, as `potential_increments` computes it: no product here
// feeds an addition, so no contraction into an FMA can change a bit; the scale is a power of two.
// (A NaN distance gives 0 here where torch gives INT64_MIN: the kNN of finite points has none.)
C10_HOST_DEVICE inline int64_t potential_increment(double d2, double d2_max) {
  d2_max = d2_max > DBL_MIN ? d2_max : DBL_MIN;  // an all-duplicate patch: every weight 1
  double w = 1.0 - d2 / d2_max;
  w = w > 0.0 ? w : 0.0;
  return static_cast<int64_t>(nearbyint(w * w * kPotentialOne));  // ties to even, as torch.round
}

inline void check_on(const at::Tensor& t, const at::Tensor& like, const char* op) {
  MSECNET_CHECK(t.device() == like.device(), op, "'s tensors must share one device, got ", t.device(), " and ",
                like.device());
}

// idx (m, k) int64 and dist2 (m, k) float, contiguous; rows (m,) int64; 1 <= inner <= k.
inline void check_cover_table(const at::Tensor& idx, const at::Tensor& dist2, const at::Tensor& rows,
                              int64_t num_points, int64_t inner) {
  for (const at::Tensor* t : {&dist2, &rows}) check_on(*t, idx, "cover_table");
  MSECNET_CHECK(idx.dim() == 2 && idx.scalar_type() == at::kLong && idx.is_contiguous(),
                "cover_table's idx must be a contiguous (m, k) int64 tensor, got ", idx.scalar_type(), " ", idx.sizes());
  MSECNET_CHECK(dist2.sizes() == idx.sizes() && (dist2.scalar_type() == at::kFloat || dist2.scalar_type() == at::kDouble) &&
                dist2.is_contiguous(), "cover_table's dist2 must be a contiguous float32 or float64 tensor shaped like idx ",
                idx.sizes(), ", got ",
                dist2.scalar_type(), " ", dist2.sizes());
  MSECNET_CHECK(rows.dim() == 1 && rows.numel() == idx.size(0) && rows.scalar_type() == at::kLong &&
                rows.is_contiguous(), "cover_table's rows must be (m,) = (", idx.size(0), ",) int64, got ",
                rows.scalar_type(), " ", rows.sizes());
  MSECNET_CHECK(1 <= inner && inner <= idx.size(1), "inner must lie in [1, k = ", idx.size(1), "], got ", inner);
  MSECNET_CHECK(num_points >= 0 && num_points < INT32_MAX, "num_points must lie in [0, 2**31 - 1), got ", num_points);
}

// potential, rows (m,), bound (2,), among (m, m) with unit column stride (a slice of a wider table
// is fine): int64, one device.
inline void check_cover_replay(const at::Tensor& potential, const at::Tensor& rows, const at::Tensor& bound,
                               const at::Tensor& among) {
  for (const at::Tensor* t : {&potential, &rows, &bound, &among}) {
    MSECNET_CHECK(t->scalar_type() == at::kLong, "cover_replay takes int64 tensors, got ", t->scalar_type());
    check_on(*t, potential, "cover_replay");
  }
  const int64_t m = potential.numel();
  MSECNET_CHECK(potential.dim() == 1 && rows.dim() == 1 && rows.numel() == m, "potential and rows must be (m,)");
  MSECNET_CHECK(potential.is_contiguous() && rows.is_contiguous() && bound.is_contiguous(),
                "potential, rows and bound must be contiguous");
  MSECNET_CHECK(among.dim() == 2 && among.size(0) == m && among.size(1) == m && (m == 0 || among.stride(1) == 1),
                "among must be (m, m) with contiguous rows");
  MSECNET_CHECK(bound.numel() == 2, "bound must be (potential, row) of the first non-candidate, or (-1, -1)");
}

// picks (m,), count (1,), idx (m, k), increments (m, inner <= k), potential (n,): int64, contiguous;
// covered (n,) bool; one device.
inline void check_cover_commit(const at::Tensor& picks, const at::Tensor& count, const at::Tensor& idx,
                               const at::Tensor& increments, const at::Tensor& covered, const at::Tensor& potential) {
  for (const at::Tensor* t : {&picks, &count, &idx, &increments, &potential}) {
    MSECNET_CHECK(t->scalar_type() == at::kLong && t->is_contiguous(),
                  "cover_commit takes contiguous int64 picks, count, idx, increments and potential, got ",
                  t->scalar_type());
    check_on(*t, idx, "cover_commit");
  }
  check_on(covered, idx, "cover_commit");
  MSECNET_CHECK(idx.dim() == 2, "cover_commit's idx must be (m, k), got ", idx.sizes());
  const int64_t m = idx.size(0);
  MSECNET_CHECK(picks.dim() == 1 && picks.numel() == m && count.numel() == 1,
                "cover_commit's picks must be (m,) = (", m, ",) and count (1,), as cover_replay returns them");
  MSECNET_CHECK(increments.dim() == 2 && increments.size(0) == m && increments.size(1) <= idx.size(1),
                "cover_commit's increments must be (m, inner) with inner <= k, got ", increments.sizes());
  MSECNET_CHECK(covered.dim() == 1 && covered.scalar_type() == at::kBool && covered.is_contiguous() &&
                potential.dim() == 1 && potential.numel() == covered.numel(),
                "cover_commit's covered must be a contiguous (n,) bool tensor and potential (n,), got ",
                covered.scalar_type(), " ", covered.sizes(), " and ", potential.sizes());
  MSECNET_CHECK(m < INT32_MAX, "cover_commit takes fewer than 2**31 - 1 candidates");
}

}  // namespace msecnet

// Argument checks of cover_replay (the replay step of the full-cloud patch cover), shared by its
// CPU and CUDA launchers.
#pragma once
#include <ATen/ATen.h>

#include "common.h"

namespace msecnet {

// potential, rows (m,), bound (2,), among (m, m) with unit column stride (a slice of a wider table
// is fine): int64, one device.
inline void check_cover_replay(const at::Tensor& potential, const at::Tensor& rows, const at::Tensor& bound,
                               const at::Tensor& among) {
  for (const at::Tensor* t : {&potential, &rows, &bound, &among}) {
    MSECNET_CHECK(t->scalar_type() == at::kLong, "cover_replay takes int64 tensors, got ", t->scalar_type());
    MSECNET_CHECK(t->device() == potential.device(), "cover_replay's tensors must share one device, got ",
                  t->device(), " and ", potential.device());
  }
  const int64_t m = potential.numel();
  MSECNET_CHECK(potential.dim() == 1 && rows.dim() == 1 && rows.numel() == m, "potential and rows must be (m,)");
  MSECNET_CHECK(potential.is_contiguous() && rows.is_contiguous() && bound.is_contiguous(),
                "potential, rows and bound must be contiguous");
  MSECNET_CHECK(among.dim() == 2 && among.size(0) == m && among.size(1) == m && (m == 0 || among.stride(1) == 1),
                "among must be (m, m) with contiguous rows");
  MSECNET_CHECK(bound.numel() == 2, "bound must be (potential, row) of the first non-candidate, or (-1, -1)");
}

}  // namespace msecnet

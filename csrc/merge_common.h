// The fold of the full-cloud merge (msecnet/inference/merge.py), shared by its CPU and CUDA kernels:
// argument checks and the one step of arithmetic, written so both backends round like the wave
// loop of tensor ops that defines it (every product and sum rounded on its own, no fused multiply-add).
#pragma once
#include <ATen/ATen.h>
#include <c10/macros/Macros.h>

#include "common.h"

namespace msecnet {

inline void check_merge_fold(const at::Tensor& pred, const at::Tensor& rows, const at::Tensor& vectors) {
  MSECNET_CHECK(pred.dim() == 2 && pred.size(1) == 3 && pred.scalar_type() == at::kFloat && pred.is_contiguous(),
                "pred must be a contiguous (n, 3) float32 tensor, got ", pred.scalar_type(), " ", pred.sizes());
  MSECNET_CHECK(rows.dim() == 1 && rows.scalar_type() == at::kLong && rows.is_contiguous(),
                "rows must be a contiguous (E,) int64 tensor, got ", rows.scalar_type(), " ", rows.sizes());
  MSECNET_CHECK(vectors.dim() == 2 && vectors.size(0) == rows.size(0) && vectors.size(1) == 3 &&
                    vectors.scalar_type() == at::kFloat && vectors.is_contiguous(),
                "vectors must be a contiguous (E, 3) float32 tensor with a row per entry of rows, got ",
                vectors.scalar_type(), " ", vectors.sizes());
  for (const at::Tensor* t : {&rows, &vectors})
    MSECNET_CHECK(t->device() == pred.device(), "merge_fold's tensors must share one device, got ", t->device(),
                  " and ", pred.device());
}

C10_HOST_DEVICE inline float mul_rn(float a, float b) {
#ifdef __CUDA_ARCH__
  return __fmul_rn(a, b);
#else
  return a * b;
#endif
}
C10_HOST_DEVICE inline float add_rn(float a, float b) {
#ifdef __CUDA_ARCH__
  return __fadd_rn(a, b);
#else
  return a + b;
#endif
}

// c <- decay c + (gain s) v with s = -1 where <c, v> < 0, else +1 (the first prediction keeps its sign).
C10_HOST_DEVICE inline void fold_step(float* c, const float* v, float decay, float gain) {
  const float dot = add_rn(add_rn(mul_rn(c[0], v[0]), mul_rn(c[1], v[1])), mul_rn(c[2], v[2]));
  const float weight = mul_rn(gain, dot < 0.0f ? -1.0f : 1.0f);
  for (int d = 0; d < 3; ++d) c[d] = add_rn(mul_rn(decay, c[d]), mul_rn(weight, v[d]));
}

}  // namespace msecnet

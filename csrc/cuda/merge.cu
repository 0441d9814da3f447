// The fold of the full-cloud merge on CUDA: one thread per point folds its entries in entry order
// (the inverse map lists them so). One kernel after the map's sort, where the wave loop of tensor
// ops needs a host sync and ~10 launches per wave.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <algorithm>

#include "gather_common.h"
#include "merge_common.h"

namespace msecnet {
namespace cuda {
namespace {

constexpr int kFoldThreads = 256;

__global__ void __launch_bounds__(kFoldThreads) merge_fold_kernel(
    const int64_t* __restrict__ order, const int64_t* __restrict__ row_ptr, const float* __restrict__ vectors,
    float* __restrict__ out, int64_t n, int64_t entries, float decay, float gain) {
  // The map parks rows outside [0, n) past its last bucket: any there is a caller's error.
  if (blockIdx.x == 0 && threadIdx.x == 0)
    CUDA_KERNEL_ASSERT_MSG(row_ptr[n] == entries, "msecnet: merge_fold rows outside 0..n-1");
  for (int64_t r = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; r < n; r += int64_t(gridDim.x) * blockDim.x) {
    const int64_t begin = row_ptr[r], end = row_ptr[r + 1];
    if (begin == end) continue;
    float c[3] = {out[r * 3], out[r * 3 + 1], out[r * 3 + 2]};
    for (int64_t p = begin; p < end; ++p) {
      const int64_t e = order[p];
      const float v[3] = {vectors[e * 3], vectors[e * 3 + 1], vectors[e * 3 + 2]};
      fold_step(c, v, decay, gain);
    }
    for (int d = 0; d < 3; ++d) out[r * 3 + d] = c[d];
  }
}

at::Tensor merge_fold_cuda(const at::Tensor& pred, const at::Tensor& rows, const at::Tensor& vectors, double decay,
                           double gain) {
  check_merge_fold(pred, rows, vectors);
  const c10::cuda::CUDAGuard guard(pred.device());
  const int64_t n = pred.size(0);
  at::Tensor out = pred.clone();
  if (rows.numel() == 0 || n == 0) return out;
  const InverseMap inv = inverse_map(rows, n);
  const int64_t blocks = std::min<int64_t>((n + kFoldThreads - 1) / kFoldThreads, 1 << 16);
  merge_fold_kernel<<<static_cast<unsigned>(blocks), kFoldThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
      inv.order.const_data_ptr<int64_t>(), inv.row_ptr.const_data_ptr<int64_t>(), vectors.const_data_ptr<float>(),
      out.mutable_data_ptr<float>(), n, rows.numel(), static_cast<float>(decay), static_cast<float>(gain));
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) { m.impl("merge_fold", &cuda::merge_fold_cuda); }

}  // namespace msecnet

// The replay step of the batched patch cover on CUDA (msecnet/inference/cover.py, `patch_cover`):
// the same sequential steps as csrc/cpu/cover.cpp, run by one block next to the pass's table, so
// the pass neither copies its (m, m) table to the host nor waits for the device before the next
// step is queued. Each step is a block-wide argmin over the candidates and one row of adds.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstdint>

#include "cover_common.h"

namespace msecnet {
namespace cuda {
namespace {

constexpr int kReplayThreads = 1024;
constexpr int kWarps = kReplayThreads / 32;
constexpr int64_t kNone = INT64_MAX;

// (potential, row, slot) with the smaller (potential, row) of a and b; slot -1 = empty.
struct Key {
  int64_t potential, row, slot;
};
__device__ __forceinline__ bool before(const Key& a, const Key& b) {  // (potential, row, slot) order, as the CPU's
  return a.potential < b.potential ||
         (a.potential == b.potential && (a.row < b.row || (a.row == b.row && a.slot < b.slot)));
}
__device__ __forceinline__ Key warp_min(Key k) {
  for (int offset = 16; offset > 0; offset /= 2) {
    const Key other{__shfl_down_sync(0xffffffffu, k.potential, offset), __shfl_down_sync(0xffffffffu, k.row, offset),
                    __shfl_down_sync(0xffffffffu, k.slot, offset)};
    if (before(other, k)) k = other;
  }
  return k;
}

// p: scratch (m,) holding the running potentials, each entry owned by one thread.
__global__ void __launch_bounds__(kReplayThreads) cover_replay_kernel(
    const int64_t* __restrict__ potential, const int64_t* __restrict__ rows, const int64_t* __restrict__ bound,
    const int64_t* __restrict__ among, int64_t stride, int64_t* __restrict__ p, int64_t* __restrict__ picks,
    int64_t* __restrict__ count, int64_t m) {
  __shared__ Key warp_best[kWarps];
  __shared__ int64_t pick;
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  const int64_t bound_potential = bound[0], bound_row = bound[1];
  for (int64_t s = threadIdx.x; s < m; s += blockDim.x) {
    p[s] = potential[s];
    picks[s] = -1;
  }
  int64_t steps = 0;
  for (; steps < m; ++steps) {
    Key best{kNone, kNone, -1};
    for (int64_t s = threadIdx.x; s < m; s += blockDim.x) {
      const Key k{p[s], rows[s], s};
      if (before(k, best)) best = k;
    }
    best = warp_min(best);
    if (lane == 0) warp_best[warp] = best;
    __syncthreads();
    if (warp == 0) {
      best = lane < kWarps ? warp_best[lane] : Key{kNone, kNone, -1};
      best = warp_min(best);
      if (lane == 0) {
        const bool beaten = bound_row >= 0 && (best.potential > bound_potential ||
                                               (best.potential == bound_potential && best.row > bound_row));
        pick = beaten ? -1 : best.slot;
        if (!beaten) picks[steps] = best.slot;
      }
    }
    __syncthreads();  // everyone reads `pick`; it is written again only after the next step's barrier
    const int64_t j = pick;
    if (j < 0) break;
    const int64_t* added = among + j * stride;
    for (int64_t s = threadIdx.x; s < m; s += blockDim.x) p[s] += added[s];
  }
  if (threadIdx.x == 0) *count = steps;
}

std::tuple<at::Tensor, at::Tensor> cover_replay_cuda(const at::Tensor& potential, const at::Tensor& rows,
                                                     const at::Tensor& bound, const at::Tensor& among) {
  check_cover_replay(potential, rows, bound, among);
  const c10::cuda::CUDAGuard guard(potential.device());
  const int64_t m = potential.numel();
  at::Tensor picks = at::empty({m}, potential.options());
  at::Tensor count = at::zeros({1}, potential.options());
  if (m == 0) return {picks, count};
  at::Tensor scratch = at::empty({m}, potential.options());
  cover_replay_kernel<<<1, kReplayThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
      potential.const_data_ptr<int64_t>(), rows.const_data_ptr<int64_t>(), bound.const_data_ptr<int64_t>(),
      among.const_data_ptr<int64_t>(), among.stride(0), scratch.mutable_data_ptr<int64_t>(),
      picks.mutable_data_ptr<int64_t>(), count.mutable_data_ptr<int64_t>(), m);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {picks, count};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) { m.impl("cover_replay", &cuda::cover_replay_cuda); }

}  // namespace msecnet

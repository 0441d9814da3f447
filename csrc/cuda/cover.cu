// One pass of the batched patch cover on CUDA (msecnet/inference/cover.py, `cover_passes`), as in
// csrc/cpu/cover.cpp. The table and the commit are a few kernels each where the tensor ops they replace
// were ~50 of the pass's ~75 launches, paid for in host time while the GPU waited (the pass is on the critical
// path of full-cloud inference). The replay runs its sequential steps in one block next to the
// pass's table, so the pass neither copies its (m, m) table to the host nor waits for the device
// before the next step is queued. Each step is a block-wide argmin over the candidates and one row of
// adds. Potentials are integers, so the atomics below give the same bits in any order.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <ATen/Dispatch.h>

#include <algorithm>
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

constexpr int kThreads = 256;

unsigned blocks_for(int64_t work) {
  return static_cast<unsigned>(std::min<int64_t>((work + kThreads - 1) / kThreads, 1 << 16));
}

#define GRID_STRIDE(e, work) \
  for (int64_t e = blockIdx.x * int64_t(blockDim.x) + threadIdx.x; e < (work); e += int64_t(gridDim.x) * blockDim.x)

__device__ __forceinline__ void assert_point(int64_t p, int64_t n) {
  CUDA_KERNEL_ASSERT_MSG(p >= 0 && p < n, "msecnet: cover index out of range (valid: rows 0..num_points-1)");
}

__global__ void __launch_bounds__(kThreads) set_slots_kernel(const int64_t* __restrict__ rows,
                                                             int32_t* __restrict__ slot, int64_t m, int64_t n) {
  GRID_STRIDE(j, m) {
    assert_point(rows[j], n);
    slot[rows[j]] = static_cast<int32_t>(j);
  }
}

template <typename scalar_t>
__global__ void __launch_bounds__(kThreads) cover_table_kernel(
    const int64_t* __restrict__ idx, const scalar_t* __restrict__ dist2, const int32_t* __restrict__ slot,
    int64_t* __restrict__ increments, int64_t* __restrict__ among, int64_t m, int64_t k, int64_t inner, int64_t n) {
  GRID_STRIDE(e, m * inner) {
    const int64_t s = e / inner, t = e - s * inner;
    const int64_t value = potential_increment(static_cast<double>(dist2[s * k + t]),
                                              static_cast<double>(dist2[s * k + inner - 1]));
    increments[e] = value;
    const int64_t p = idx[s * k + t];
    assert_point(p, n);
    const int32_t j = slot[p];
    if (j >= 0) among[s * m + j] = value;
  }
}

std::tuple<at::Tensor, at::Tensor> cover_table_cuda(const at::Tensor& idx, const at::Tensor& dist2,
                                                    const at::Tensor& rows, int64_t num_points, int64_t inner) {
  check_cover_table(idx, dist2, rows, num_points, inner);
  const c10::cuda::CUDAGuard guard(idx.device());
  const int64_t m = idx.size(0), k = idx.size(1);
  at::Tensor increments = at::empty({m, inner}, idx.options());
  at::Tensor among = at::zeros({m, m}, idx.options());
  if (m == 0) return {increments, among};
  // a row's place among the candidates: an O(n) fill each pass (one kernel), as the pass's sort is anyway
  at::Tensor slot = at::full({num_points}, -1, idx.options().dtype(at::kInt));
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  set_slots_kernel<<<blocks_for(m), kThreads, 0, stream>>>(rows.const_data_ptr<int64_t>(),
                                                           slot.mutable_data_ptr<int32_t>(), m, num_points);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  AT_DISPATCH_FLOATING_TYPES(dist2.scalar_type(), "cover_table", [&] {
    cover_table_kernel<scalar_t><<<blocks_for(m * inner), kThreads, 0, stream>>>(
        idx.const_data_ptr<int64_t>(), dist2.const_data_ptr<scalar_t>(), slot.const_data_ptr<int32_t>(),
        increments.mutable_data_ptr<int64_t>(), among.mutable_data_ptr<int64_t>(), m, k, inner, num_points);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {increments, among};
}

// The commit in three kernels: each point's first pick (atomicMin); the latest of those over the
// points not yet covered (atomicMax into state[n], which the first kernel sets to -1); the picks the
// cover keeps mark their points and add their increments. state: (n + 1,) int32.
constexpr int32_t kNeverPick = INT32_MAX;

__device__ __forceinline__ int64_t picked_count(const int64_t* count, int64_t m) {
  const int64_t c = *count;
  return c < 0 ? 0 : (c > m ? m : c);
}

__global__ void __launch_bounds__(kThreads) first_pick_kernel(
    const int64_t* __restrict__ picks, const int64_t* __restrict__ count, const int64_t* __restrict__ idx,
    int32_t* __restrict__ state, int64_t m, int64_t k, int64_t n) {
  if (blockIdx.x == 0 && threadIdx.x == 0) state[n] = -1;
  const int64_t picked = picked_count(count, m);
  GRID_STRIDE(e, picked * k) {
    const int64_t r = e / k, slot = picks[r];
    CUDA_KERNEL_ASSERT_MSG(slot >= 0 && slot < m, "msecnet: cover_commit's picks are not slots of the candidates");
    const int64_t p = idx[slot * k + (e - r * k)];
    assert_point(p, n);
    atomicMin(state + p, static_cast<int32_t>(r));
  }
}

__global__ void __launch_bounds__(kThreads) last_needed_kernel(const bool* __restrict__ covered,
                                                               int32_t* __restrict__ state, int64_t n) {
  int32_t last = -1;
  GRID_STRIDE(p, n) if (!covered[p]) last = max(last, state[p]);
  for (int offset = 16; offset > 0; offset /= 2) last = max(last, __shfl_down_sync(0xffffffffu, last, offset));
  if (threadIdx.x % 32 == 0 && last >= 0) atomicMax(state + n, last);
}

__global__ void __launch_bounds__(kThreads) apply_picks_kernel(
    const int64_t* __restrict__ picks, const int64_t* __restrict__ count, const int64_t* __restrict__ idx,
    const int64_t* __restrict__ increments, const int32_t* __restrict__ state, bool* __restrict__ covered,
    int64_t* __restrict__ potential, int64_t* __restrict__ out, int64_t m, int64_t k, int64_t inner, int64_t n) {
  const int64_t picked = picked_count(count, m), last_needed = state[n];  // kNeverPick: not complete
  const bool done = last_needed < picked;
  const int64_t taken = done ? last_needed + 1 : picked;
  if (blockIdx.x == 0 && threadIdx.x == 0) {
    out[0] = taken;
    out[1] = done;
  }
  GRID_STRIDE(e, taken * k) {
    const int64_t r = e / k, c = e - r * k, slot = picks[r], p = idx[slot * k + c];
    covered[p] = true;
    if (c < inner)  // two's complement: the unsigned add is the signed one
      atomicAdd(reinterpret_cast<unsigned long long*>(potential + p),
                static_cast<unsigned long long>(increments[slot * inner + c]));
  }
}

at::Tensor cover_commit_cuda(const at::Tensor& picks, const at::Tensor& count, const at::Tensor& idx,
                             const at::Tensor& increments, at::Tensor covered, at::Tensor potential) {
  check_cover_commit(picks, count, idx, increments, covered, potential);
  const c10::cuda::CUDAGuard guard(idx.device());
  const int64_t n = covered.numel(), m = idx.size(0), k = idx.size(1), inner = increments.size(1);
  at::Tensor state = at::full({n + 1}, kNeverPick, idx.options().dtype(at::kInt));
  at::Tensor out = at::empty({2}, idx.options());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const unsigned pick_blocks = std::max(1u, blocks_for(m * k));  // at least one: it sets state[n]
  first_pick_kernel<<<pick_blocks, kThreads, 0, stream>>>(picks.const_data_ptr<int64_t>(),
                                                          count.const_data_ptr<int64_t>(), idx.const_data_ptr<int64_t>(),
                                                          state.mutable_data_ptr<int32_t>(), m, k, n);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  if (n > 0) {
    last_needed_kernel<<<blocks_for(n), kThreads, 0, stream>>>(covered.const_data_ptr<bool>(),
                                                               state.mutable_data_ptr<int32_t>(), n);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  apply_picks_kernel<<<std::max(1u, blocks_for(m * k)), kThreads, 0, stream>>>(
      picks.const_data_ptr<int64_t>(), count.const_data_ptr<int64_t>(), idx.const_data_ptr<int64_t>(),
      increments.const_data_ptr<int64_t>(), state.const_data_ptr<int32_t>(), covered.mutable_data_ptr<bool>(),
      potential.mutable_data_ptr<int64_t>(), out.mutable_data_ptr<int64_t>(), m, k, inner, n);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return out;
}

#undef GRID_STRIDE

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) {
  m.impl("cover_table", &cuda::cover_table_cuda);
  m.impl("cover_replay", &cuda::cover_replay_cuda);
  m.impl("cover_commit", &cuda::cover_commit_cuda);
}

}  // namespace msecnet

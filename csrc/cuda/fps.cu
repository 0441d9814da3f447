// Farthest point sampling on CUDA: one thread block per segment, one barrier per round.
//
// The first THREADS * PPT points of a segment live in registers (running distance included) with
// their coordinates mirrored in shared memory, from where every thread reads the new sample in a
// broadcast. Points beyond that capacity (large segments) are streamed each round from global
// memory, their running distances kept in a global scratch buffer: correct for any size, fast for
// segments that fit. The block-wide argmax (ties to the lowest index) is a warp shuffle reduction,
// one write per warp to a double-buffered shared array, one __syncthreads, and a second warp
// reduction done redundantly by every warp, so the next round can start without another barrier.
// Distances use __fmul_rn/__fadd_rn in the CPU kernel's order, so both pick identical indices.
//
// No host sync: segment sizes and sample counts are read on the device, where nothing validates
// them (the Python wrapper checks values of CPU tensors only). A segment whose request cannot be met
// (more samples than points, start outside it, offsets outside the tensors) gets -1 rows, as do
// rows past sample_offsets[-1] when total_samples is larger; no access leaves points or out.
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <climits>
#include <limits>

#include "common.h"

namespace msecnet {
namespace {

__device__ __forceinline__ float sub_rn(float a, float b) { return __fsub_rn(a, b); }
__device__ __forceinline__ double sub_rn(double a, double b) { return __dsub_rn(a, b); }
__device__ __forceinline__ float sq_dist_rn(float dx, float dy, float dz) {
  return __fadd_rn(__fadd_rn(__fmul_rn(dx, dx), __fmul_rn(dy, dy)), __fmul_rn(dz, dz));
}
__device__ __forceinline__ double sq_dist_rn(double dx, double dy, double dz) {
  return __dadd_rn(__dadd_rn(__dmul_rn(dx, dx), __dmul_rn(dy, dy)), __dmul_rn(dz, dz));
}

template <typename acc_t>
__device__ __forceinline__ acc_t min_of(acc_t running, acc_t d) { return d < running ? d : running; }

template <typename acc_t>
__device__ __forceinline__ void warp_argmax(acc_t& d, int& i) {
#pragma unroll
  for (int offset = 16; offset > 0; offset /= 2) {
    const acc_t od = __shfl_xor_sync(0xffffffffu, d, offset);
    const int oi = __shfl_xor_sync(0xffffffffu, i, offset);
    if (od > d || (od == d && oi < i)) d = od, i = oi;
  }
}

template <typename scalar_t, typename acc_t, int THREADS, int PPT>
__global__ void __launch_bounds__(THREADS)
    fps_kernel(const scalar_t* __restrict__ points, int64_t num_points, const int32_t* __restrict__ offsets,
               const int32_t* __restrict__ sample_offsets, int64_t num_segments, int64_t total_samples,
               int start, acc_t* __restrict__ scratch, int64_t* __restrict__ out) {
  constexpr int CAP = THREADS * PPT;
  constexpr int WARPS = THREADS / 32;
  extern __shared__ __align__(16) unsigned char smem[];
  acc_t* sx = reinterpret_cast<acc_t*>(smem);
  acc_t* sy = sx + CAP;
  acc_t* sz = sy + CAP;
  __shared__ acc_t red_d[2][WARPS];
  __shared__ int red_i[2][WARPS];

  const int64_t s = blockIdx.x;
  const int tid = threadIdx.x, lane = tid % 32, warp = tid / 32;
  // Every offset is an int32, so int holds all of these (total_samples is clipped to send first).
  const int begin = static_cast<int>(segment_begin(offsets, s)), end = offsets[s];
  const int sbegin = static_cast<int>(segment_begin(sample_offsets, s)), send = sample_offsets[s];
  if (s == num_segments - 1)
    for (int64_t r = static_cast<int64_t>(send > 0 ? send : 0) + tid; r < total_samples; r += THREADS) out[r] = -1;
  // The rows of out this segment owns, clipped to out.
  const int lo = sbegin > 0 ? sbegin : 0, hi = send < total_samples ? send : static_cast<int>(total_samples);
  if (hi <= lo) return;
  const int rows = hi - lo;
  int64_t* seg_out = out + lo;
  if (sbegin < 0 || begin < 0 || end > num_points || send - sbegin > end - begin || start >= end - begin) {
    for (int r = tid; r < rows; r += THREADS) seg_out[r] = -1;
    return;
  }
  const int n = end - begin;

  const scalar_t* p = points + 3 * static_cast<int64_t>(begin);
  acc_t* tail_dist = scratch + begin;  // rows >= CAP
  acc_t x[PPT], y[PPT], z[PPT], d[PPT];
#pragma unroll
  for (int j = 0; j < PPT; ++j) {
    const int i = tid + j * THREADS;
    if (i < n) {
      x[j] = static_cast<acc_t>(p[3 * i]), y[j] = static_cast<acc_t>(p[3 * i + 1]), z[j] = static_cast<acc_t>(p[3 * i + 2]);
      sx[i] = x[j], sy[i] = y[j], sz[i] = z[j];
      d[j] = std::numeric_limits<acc_t>::infinity();
    } else {
      x[j] = y[j] = z[j] = 0;
      d[j] = -1;  // below every real distance: never wins
    }
  }
  for (int i = CAP + tid; i < n; i += THREADS) tail_dist[i] = std::numeric_limits<acc_t>::infinity();
  __syncthreads();

  int cur = start;
  for (int r = 0;; ++r) {
    if (tid == 0) seg_out[r] = begin + cur;
    if (r + 1 >= rows) break;
    acc_t cx, cy, cz;
    if (cur < CAP) {
      cx = sx[cur], cy = sy[cur], cz = sz[cur];
    } else {
      cx = static_cast<acc_t>(p[3 * cur]), cy = static_cast<acc_t>(p[3 * cur + 1]), cz = static_cast<acc_t>(p[3 * cur + 2]);
    }
    // Each thread visits its points in increasing index order, so a strict > keeps the lowest.
    acc_t bd = -1;
    int bi = INT_MAX;
#pragma unroll
    for (int j = 0; j < PPT; ++j) {
      d[j] = min_of(d[j], sq_dist_rn(sub_rn(x[j], cx), sub_rn(y[j], cy), sub_rn(z[j], cz)));
      if (d[j] > bd) bd = d[j], bi = tid + j * THREADS;
    }
    for (int i = CAP + tid; i < n; i += THREADS) {
      const acc_t dx = sub_rn(static_cast<acc_t>(p[3 * i]), cx), dy = sub_rn(static_cast<acc_t>(p[3 * i + 1]), cy),
                  dz = sub_rn(static_cast<acc_t>(p[3 * i + 2]), cz);
      const acc_t di = min_of(tail_dist[i], sq_dist_rn(dx, dy, dz));
      tail_dist[i] = di;
      if (di > bd) bd = di, bi = i;
    }
    warp_argmax(bd, bi);
    const int buf = r & 1;  // round r+1 writes the other buffer, so no second barrier is needed
    if (lane == 0) red_d[buf][warp] = bd, red_i[buf][warp] = bi;
    __syncthreads();
    bd = lane < WARPS ? red_d[buf][lane] : acc_t(-1);
    bi = lane < WARPS ? red_i[buf][lane] : INT_MAX;
    warp_argmax(bd, bi);
    cur = bi;
  }
}

struct Config {
  int threads, ppt;
};

template <typename scalar_t, typename acc_t, int THREADS, int PPT>
void launch(const at::Tensor& points, const at::Tensor& offsets, const at::Tensor& sample_offsets,
            int64_t total_samples, int64_t start, at::Tensor& scratch, at::Tensor& out, cudaStream_t stream) {
  auto kernel = fps_kernel<scalar_t, acc_t, THREADS, PPT>;
  const size_t smem = 3 * sizeof(acc_t) * THREADS * PPT;
  // Set on every launch, not only above 48 KB: the default limit is 48 KB minus the kernel's static
  // shared memory (red_d, red_i), so the exactly-48 KB configs would fail without it.
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem)));
  kernel<<<offsets.numel(), THREADS, smem, stream>>>(
      points.data_ptr<scalar_t>(), points.size(0), offsets.data_ptr<int32_t>(), sample_offsets.data_ptr<int32_t>(),
      offsets.numel(), total_samples, static_cast<int>(start), scratch.data_ptr<acc_t>(), out.data_ptr<int64_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

// Register capacities, smallest first; the launch takes the first that holds the mean segment.
// float64 stops at {512, 4}: the 1024-thread variants spill (64-register limit).
constexpr Config kConfigs[] = {{64, 2}, {128, 2}, {256, 2}, {256, 4}, {512, 4}, {1024, 4}, {1024, 8}};
template <typename acc_t>
constexpr int kLastConfig = sizeof(acc_t) == 8 ? 4 : 6;

template <typename scalar_t>
void dispatch(const at::Tensor& points, const at::Tensor& offsets, const at::Tensor& sample_offsets,
              int64_t total_samples, int64_t start, at::Tensor& out) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t segments = offsets.numel();
  const int64_t mean_size = (points.size(0) + segments - 1) / segments;
  int device = 0, smem_optin = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&smem_optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, device));
  const int reserved = 2 * 32 * (sizeof(acc_t) + sizeof(int)) + 1024;  // static shared memory, with slack
  int pick = 0;
  for (int c = 0; c <= kLastConfig<acc_t>; ++c) {
    const int64_t cap = int64_t(kConfigs[c].threads) * kConfigs[c].ppt;
    if (3 * sizeof(acc_t) * cap + reserved > static_cast<size_t>(smem_optin)) break;
    pick = c;
    if (cap >= mean_size) break;
  }
  at::Tensor scratch = at::empty({points.size(0)}, points.options().dtype(c10::CppTypeToScalarType<acc_t>::value));
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  switch (pick) {
#define MSECNET_FPS_CASE(c, T, P) \
  case c: launch<scalar_t, acc_t, T, P>(points, offsets, sample_offsets, total_samples, start, scratch, out, stream); break;
    MSECNET_FPS_CASE(0, 64, 2)
    MSECNET_FPS_CASE(1, 128, 2)
    MSECNET_FPS_CASE(2, 256, 2)
    MSECNET_FPS_CASE(3, 256, 4)
    MSECNET_FPS_CASE(4, 512, 4)
#undef MSECNET_FPS_CASE
    default:
      if constexpr (kLastConfig<acc_t> == 6) {
        if (pick == 5) launch<scalar_t, acc_t, 1024, 4>(points, offsets, sample_offsets, total_samples, start, scratch, out, stream);
        else launch<scalar_t, acc_t, 1024, 8>(points, offsets, sample_offsets, total_samples, start, scratch, out, stream);
      }
  }
}

at::Tensor fps_cuda(const at::Tensor& points, const at::Tensor& offsets, const at::Tensor& sample_offsets,
                    int64_t total_samples, int64_t start) {
  check_points(points, "points");
  check_offsets(offsets, "offsets", points);
  check_offsets(sample_offsets, "sample_offsets", points);
  MSECNET_CHECK(offsets.numel() == sample_offsets.numel(), "offsets has ", offsets.numel(),
                " segments but sample_offsets has ", sample_offsets.numel());
  MSECNET_CHECK(start >= 0 && start <= INT_MAX, "start must be a non-negative local index, got ", start);
  MSECNET_CHECK(total_samples >= 0, "total_samples must be non-negative, got ", total_samples);
  MSECNET_CHECK(offsets.numel() > 0 || total_samples == 0, "total_samples = ", total_samples, " but there are no segments");
  // Local offsets 3 * i are int in the kernel.
  MSECNET_CHECK(points.size(0) <= INT_MAX / 3, "fps takes at most ", INT_MAX / 3, " points, got ", points.size(0));
  c10::cuda::CUDAGuard guard(points.device());
  at::Tensor out = at::empty({total_samples}, offsets.options().dtype(at::kLong));
  if (total_samples == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, points.scalar_type(), "msecnet_fps_cuda",
                                  [&] { dispatch<scalar_t>(points, offsets, sample_offsets, total_samples, start, out); });
  return out;
}

}  // namespace
}  // namespace msecnet

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) { m.impl("fps", &msecnet::fps_cuda); }

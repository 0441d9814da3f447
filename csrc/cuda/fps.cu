// Farthest point sampling on CUDA: one thread block per segment, one barrier per round; on Hopper,
// segments larger than one block holds get a thread-block cluster each (see fps_cluster_kernel).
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
#include <cooperative_groups.h>
#include <torch/library.h>

#include <climits>
#include <limits>
#include <type_traits>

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

// The part of out that segment s owns. With `fill`, threads tid = 0, stride, ... write -1 to the rows
// it cannot fill (a request that cannot be met) and, for the last segment, to the rows past its end;
// rows = 0 means there is nothing left to sample. Every offset is an int32, so int holds all of these.
struct Segment {
  int begin, n, rows;
  int64_t* out;
};
__device__ __forceinline__ Segment plan_segment(int64_t s, int64_t num_points, const int32_t* __restrict__ offsets,
                                                const int32_t* __restrict__ sample_offsets, int64_t num_segments,
                                                int64_t total_samples, int start, int64_t* __restrict__ out, bool fill,
                                                int tid, int stride) {
  const int begin = static_cast<int>(segment_begin(offsets, s)), end = offsets[s];
  const int sbegin = static_cast<int>(segment_begin(sample_offsets, s)), send = sample_offsets[s];
  if (fill && s == num_segments - 1)
    for (int64_t r = static_cast<int64_t>(send > 0 ? send : 0) + tid; r < total_samples; r += stride) out[r] = -1;
  // The rows of out this segment owns, clipped to out.
  const int lo = sbegin > 0 ? sbegin : 0, hi = send < total_samples ? send : static_cast<int>(total_samples);
  if (hi <= lo) return {begin, 0, 0, out};
  const int rows = hi - lo;
  int64_t* seg_out = out + lo;
  if (sbegin < 0 || begin < 0 || end > num_points || send - sbegin > end - begin || start >= end - begin) {
    if (fill)
      for (int r = tid; r < rows; r += stride) seg_out[r] = -1;
    return {begin, 0, 0, out};
  }
  return {begin, end - begin, rows, seg_out};
}

// A thread's share of a range [base, limit) of segment rows: rows base + tid + j * THREADS, in
// registers for j < PPT (coordinates mirrored to shared memory, indexed from base), the rest
// streamed from global memory each round with their running distances in global scratch.
template <typename scalar_t, typename acc_t, int THREADS, int PPT>
struct ThreadPoints {
  static constexpr int CAP = THREADS * PPT;
  acc_t x[PPT], y[PPT], z[PPT], d[PPT];
  const scalar_t* p;  // the segment's coordinates
  acc_t* tail_dist;   // the segment's scratch distances
  int base, limit, tid;

  __device__ void load(acc_t* sx, acc_t* sy, acc_t* sz) {
#pragma unroll
    for (int j = 0; j < PPT; ++j) {
      const int i = base + tid + j * THREADS;
      if (i < limit) {
        x[j] = static_cast<acc_t>(p[3 * i]), y[j] = static_cast<acc_t>(p[3 * i + 1]), z[j] = static_cast<acc_t>(p[3 * i + 2]);
        sx[i - base] = x[j], sy[i - base] = y[j], sz[i - base] = z[j];
        d[j] = std::numeric_limits<acc_t>::infinity();
      } else {
        x[j] = y[j] = z[j] = 0;
        d[j] = -1;  // below every real distance: never wins
      }
    }
    for (int i = base + CAP + tid; i < limit; i += THREADS) tail_dist[i] = std::numeric_limits<acc_t>::infinity();
  }

  // Coordinates of row i of the range (resident rows from shared memory).
  __device__ void coords(int i, const acc_t* sx, const acc_t* sy, const acc_t* sz, acc_t& cx, acc_t& cy, acc_t& cz) const {
    if (i - base < CAP) {
      cx = sx[i - base], cy = sy[i - base], cz = sz[i - base];
    } else {
      cx = static_cast<acc_t>(p[3 * i]), cy = static_cast<acc_t>(p[3 * i + 1]), cz = static_cast<acc_t>(p[3 * i + 2]);
    }
  }

  // Fold the new sample into the running distances; the farthest row (ties to the lowest: each
  // thread visits its rows in increasing order and keeps the first of equals), or (-1, INT_MAX).
  __device__ void fold(acc_t cx, acc_t cy, acc_t cz, acc_t& bd, int& bi) {
    bd = -1;
    bi = INT_MAX;
#pragma unroll
    for (int j = 0; j < PPT; ++j) {
      d[j] = min_of(d[j], sq_dist_rn(sub_rn(x[j], cx), sub_rn(y[j], cy), sub_rn(z[j], cz)));
      if (d[j] > bd) bd = d[j], bi = base + tid + j * THREADS;
    }
    for (int i = base + CAP + tid; i < limit; i += THREADS) {
      const acc_t dx = sub_rn(static_cast<acc_t>(p[3 * i]), cx), dy = sub_rn(static_cast<acc_t>(p[3 * i + 1]), cy),
                  dz = sub_rn(static_cast<acc_t>(p[3 * i + 2]), cz);
      const acc_t di = min_of(tail_dist[i], sq_dist_rn(dx, dy, dz));
      tail_dist[i] = di;
      if (di > bd) bd = di, bi = i;
    }
  }
};

// Block-wide argmax of every thread's (bd, bi): warp reduction, one write per warp to the round's
// half of a double-buffered shared array, one barrier, and a second warp reduction done
// redundantly by every warp, so the next round can start without another barrier.
template <typename acc_t, int WARPS>
__device__ __forceinline__ void block_argmax(acc_t& bd, int& bi, acc_t (*red_d)[WARPS], int (*red_i)[WARPS], int buf) {
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32;
  warp_argmax(bd, bi);
  if (lane == 0) red_d[buf][warp] = bd, red_i[buf][warp] = bi;
  __syncthreads();
  bd = lane < WARPS ? red_d[buf][lane] : acc_t(-1);
  bi = lane < WARPS ? red_i[buf][lane] : INT_MAX;
  warp_argmax(bd, bi);
}

// The block's resident coordinates: three arrays of CAP in dynamic shared memory.
template <typename acc_t, int CAP>
struct SharedCoords {
  acc_t *x, *y, *z;
  __device__ SharedCoords() {
    extern __shared__ __align__(16) unsigned char smem[];
    x = reinterpret_cast<acc_t*>(smem), y = x + CAP, z = y + CAP;
  }
};

template <typename scalar_t, typename acc_t, int THREADS, int PPT>
__global__ void __launch_bounds__(THREADS)
    fps_kernel(const scalar_t* __restrict__ points, int64_t num_points, const int32_t* __restrict__ offsets,
               const int32_t* __restrict__ sample_offsets, int64_t num_segments, int64_t total_samples,
               int start, acc_t* __restrict__ scratch, int64_t* __restrict__ out) {
  constexpr int WARPS = THREADS / 32;
  const SharedCoords<acc_t, THREADS * PPT> resident;
  __shared__ acc_t red_d[2][WARPS];
  __shared__ int red_i[2][WARPS];

  const int tid = threadIdx.x;
  const Segment seg = plan_segment(blockIdx.x, num_points, offsets, sample_offsets, num_segments, total_samples,
                                   start, out, true, tid, THREADS);
  if (seg.rows == 0) return;
  const scalar_t* p = points + 3 * static_cast<int64_t>(seg.begin);
  ThreadPoints<scalar_t, acc_t, THREADS, PPT> pts{{}, {}, {}, {}, p, scratch + seg.begin, 0, seg.n, tid};
  pts.load(resident.x, resident.y, resident.z);
  __syncthreads();

  int cur = start;
  for (int r = 0;; ++r) {
    if (tid == 0) seg.out[r] = seg.begin + cur;
    if (r + 1 >= seg.rows) break;
    acc_t cx, cy, cz, bd;
    pts.coords(cur, resident.x, resident.y, resident.z, cx, cy, cz);
    pts.fold(cx, cy, cz, bd, cur);
    block_argmax<acc_t, WARPS>(bd, cur, red_d, red_i, r & 1);
  }
}

// A segment too large for one block's registers gets a cluster of CLUSTER blocks (Hopper, fp32
// distances), each holding a contiguous 1/CLUSTER of it. A round: every warp publishes its farthest
// row in shared memory, one block barrier, warp 0 reduces them to the block's candidate
// (coordinates, distance, row), one cluster barrier, then every warp reads the CLUSTER candidates
// through distributed shared memory, one per lane, and reduces them itself. (Every warp reading all
// CLUSTER x WARPS warp candidates instead moved 8x the remote bytes.) Both stages are
// double-buffered by round parity: nothing of round r + 2 is written before every block has passed
// round r + 1's cluster barrier, after its reads of round r.
template <typename scalar_t, int THREADS, int PPT>
__global__ void __launch_bounds__(THREADS)
    fps_cluster_kernel(const scalar_t* __restrict__ points, int64_t num_points, const int32_t* __restrict__ offsets,
                       const int32_t* __restrict__ sample_offsets, int64_t num_segments, int64_t total_samples,
                       int start, float* __restrict__ scratch, int64_t* __restrict__ out) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 900
  namespace cg = cooperative_groups;
  constexpr int WARPS = THREADS / 32;
  const SharedCoords<float, THREADS * PPT> resident;
  __shared__ float warp_d[2][WARPS];  // each warp's farthest row
  __shared__ int warp_i[2][WARPS];
  __shared__ float4 cand[2];  // (x, y, z, distance) of the block's farthest row
  __shared__ int cand_i[2];

  const cg::cluster_group cluster = cg::this_cluster();
  const int rank = static_cast<int>(cluster.block_rank()), blocks = static_cast<int>(cluster.num_blocks());
  const int tid = threadIdx.x, lane = tid % 32, warp = tid / 32;
  // The plan is the same in every block of the cluster; rank 0 writes its -1 rows.
  const Segment seg = plan_segment(blockIdx.x / blocks, num_points, offsets, sample_offsets, num_segments,
                                   total_samples, start, out, rank == 0, tid, THREADS);
  if (seg.rows == 0) return;  // uniform over the cluster: no block waits at a barrier for it
  const int part = (seg.n + blocks - 1) / blocks;
  const int lo = min(seg.n, rank * part), hi = min(seg.n, lo + part);
  const scalar_t* p = points + 3 * static_cast<int64_t>(seg.begin);
  ThreadPoints<scalar_t, float, THREADS, PPT> pts{{}, {}, {}, {}, p, scratch + seg.begin, lo, hi, tid};
  pts.load(resident.x, resident.y, resident.z);
  __syncthreads();  // a lane may read a row another thread of its warp loaded into shared memory

  int cur = start;
  float cx = static_cast<float>(p[3 * cur]), cy = static_cast<float>(p[3 * cur + 1]), cz = static_cast<float>(p[3 * cur + 2]);
  for (int r = 0;; ++r) {
    if (rank == 0 && tid == 0) seg.out[r] = seg.begin + cur;
    if (r + 1 >= seg.rows) break;
    const int buf = r & 1;
    float bd;
    int bi;
    pts.fold(cx, cy, cz, bd, bi);
    warp_argmax(bd, bi);
    if (lane == 0) warp_d[buf][warp] = bd, warp_i[buf][warp] = bi;
    __syncthreads();
    if (warp == 0) {
      float wd = lane < WARPS ? warp_d[buf][lane] : -1.f;
      int wi = lane < WARPS ? warp_i[buf][lane] : INT_MAX;
      warp_argmax(wd, wi);
      if (lane == 0) {
        float bx = 0, by = 0, bz = 0;
        if (wi != INT_MAX) pts.coords(wi, resident.x, resident.y, resident.z, bx, by, bz);
        cand[buf] = make_float4(bx, by, bz, wd);
        cand_i[buf] = wi;
      }
    }
    cluster.sync();
    // Lane l reads block l's candidate (blocks <= 32), then the warp reduces them.
    float4 best = make_float4(0, 0, 0, -1);
    int best_i = INT_MAX;
    if (lane < blocks) {
      best = *cluster.map_shared_rank(&cand[buf], lane);
      best_i = *cluster.map_shared_rank(&cand_i[buf], lane);
    }
    float wd = best.w;
    int wi = best_i;
    warp_argmax(wd, wi);
    const int src = __ffs(__ballot_sync(0xffffffffu, best_i == wi)) - 1;  // a lane that holds it
    cur = wi;
    cx = __shfl_sync(0xffffffffu, best.x, src), cy = __shfl_sync(0xffffffffu, best.y, src);
    cz = __shfl_sync(0xffffffffu, best.z, src);
  }
  cluster.sync();  // no block leaves while another may still read its candidates
#endif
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

// Segments beyond one block's registers: a cluster of 16 blocks each (8 where 16 cannot be
// scheduled), 256 threads x 32 rows per block (few warps: a round is mostly synchronisation), so
// clouds up to 131 072 (65 536) points stay on chip. Returns false where no cluster can run (before Hopper); the one-block kernel runs then.
template <typename scalar_t>
bool launch_cluster(const at::Tensor& points, const at::Tensor& offsets, const at::Tensor& sample_offsets,
                    int64_t total_samples, int64_t start, at::Tensor& scratch, at::Tensor& out, cudaStream_t stream) {
  constexpr int THREADS = 256, PPT = 32;
  int device = 0, major = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device));
  if (major < 9) return false;
  auto kernel = fps_cluster_kernel<scalar_t, THREADS, PPT>;
  // A build without a Hopper target runs PTX of an older one, where the kernel body is empty.
  cudaFuncAttributes attributes;
  C10_CUDA_CHECK(cudaFuncGetAttributes(&attributes, kernel));
  if (attributes.ptxVersion < 90) return false;
  const int smem = 3 * sizeof(float) * THREADS * PPT;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, smem));
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeNonPortableClusterSizeAllowed, 1));
  for (const unsigned blocks : {16u, 8u}) {
    cudaLaunchAttribute attr;
    attr.id = cudaLaunchAttributeClusterDimension;
    attr.val.clusterDim.x = blocks, attr.val.clusterDim.y = 1, attr.val.clusterDim.z = 1;
    cudaLaunchConfig_t cfg = {};
    cfg.gridDim = dim3(static_cast<unsigned>(offsets.numel()) * blocks);
    cfg.blockDim = dim3(THREADS);
    cfg.dynamicSmemBytes = smem;
    cfg.stream = stream;
    cfg.attrs = &attr;
    cfg.numAttrs = 1;
    int clusters = 0;
    if (cudaOccupancyMaxActiveClusters(&clusters, kernel, &cfg) != cudaSuccess || clusters == 0) {
      (void)cudaGetLastError();  // clear the error of a cluster size the device refuses
      continue;
    }
    C10_CUDA_CHECK(cudaLaunchKernelEx(&cfg, kernel, static_cast<const scalar_t*>(points.data_ptr<scalar_t>()),
                                      points.size(0), static_cast<const int32_t*>(offsets.data_ptr<int32_t>()),
                                      static_cast<const int32_t*>(sample_offsets.data_ptr<int32_t>()), offsets.numel(),
                                      total_samples, static_cast<int>(start), scratch.data_ptr<float>(),
                                      out.data_ptr<int64_t>()));
    return true;
  }
  return false;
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
  constexpr int64_t kBlockCap = 1024 * 8;  // the largest one-block config
  if constexpr (std::is_same_v<acc_t, float>) {
    if (mean_size > kBlockCap && launch_cluster<scalar_t>(points, offsets, sample_offsets, total_samples, start,
                                                           scratch, out, stream))
      return;
  }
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

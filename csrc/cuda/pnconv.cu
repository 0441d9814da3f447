// The eval-mode PN-conv after its hoisted product, in one kernel (pnconv_pool, csrc/msecnet.cpp):
// relu(max_j relu(g[idx_ij] + offset_ij W_o^T) W^T + b). The (m, k, C) rows of the first layer and
// of the second never reach global memory, where gather_offset_linear, a GEMM and amax would write
// and read each of them once.
//
// A block owns whole centres, 128 / k of them (<= 128 (centre, neighbour) rows), and BN output
// columns. Per chunk of KC input channels it builds the first layer's rows in shared memory (the
// gathered row plus the offset product, through relu), stages the matching columns of W, and
// multiplies on tensor cores (WMMA 16x16x16, fp32 accumulators; 32x32 of the tile per warp). The
// next chunk's global loads are issued before the current chunk's products, so their latency hides
// behind them. Then the accumulators go to shared memory (reusing the operand buffers) and each
// output is the max over its centre's k rows, plus the bias, through relu, rounded once.
//
// float16 / bfloat16 with C_in % 8 == 0, 16-byte aligned tensors, k <= 128 and sm_80 or newer take
// the kernel; everything else takes the three steps (pnconv_pool_steps in gather_common.h).
#include <mma.h>
#include <torch/library.h>

#include <algorithm>

#include "cuda/gather_vec.cuh"

namespace msecnet {
namespace cuda {
namespace {

constexpr int kTileRows = 128;  // (centre, neighbour) rows of a block
constexpr int kPad = 8;         // elements of padding per shared row: fragment loads spread over banks

template <typename T> struct WmmaType;
template <> struct WmmaType<at::Half> { using type = __half; };
template <> struct WmmaType<at::BFloat16> { using type = __nv_bfloat16; };

template <int BN, int KC>
struct Tile {
  static constexpr int kWarps = (kTileRows / 32) * (BN / 32);
  static constexpr int kThreads = 32 * kWarps;
  static constexpr int kLd = KC + kPad;     // operand rows in shared memory, elements
  static constexpr int kLdOut = BN + 4;     // fp32 staging rows
  static constexpr int kPacksPerRow = KC / 8;
  static constexpr int kAPacks = kTileRows * kPacksPerRow / kThreads;  // per thread and chunk
  static constexpr int kBPacks = BN * kPacksPerRow / kThreads;
  static constexpr size_t kOperandBytes = size_t(kTileRows + BN) * kLd * 2;
  static constexpr size_t kStageBytes = size_t(kTileRows) * kLdOut * 4;
  static constexpr size_t kSmem = kOperandBytes > kStageBytes ? kOperandBytes : kStageBytes;
  static_assert(kThreads % kPacksPerRow == 0, "a thread's packs must share their channels");
  static_assert(kAPacks >= 1 && kBPacks >= 1, "every thread loads a pack of each operand");
};

// max that keeps NaN, as amax does.
__device__ __forceinline__ float max_nan(float a, float b) { return (a > b || a != a) ? a : b; }

template <typename T, int BN, int KC>
__global__ void __launch_bounds__(Tile<BN, KC>::kThreads) pnconv_pool_kernel(
    const T* __restrict__ g, const int64_t* __restrict__ idx, const T* __restrict__ offset,
    const T* __restrict__ wt, const T* __restrict__ weight, const T* __restrict__ bias, T* __restrict__ out,
    int64_t n, int64_t m, int k, int K, int N, int centres_per_tile, int col_tiles) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  namespace wmma = nvcuda::wmma;
  using L = Tile<BN, KC>;
  using W = typename WmmaType<T>::type;
  using P = Pack<T, 8>;
  extern __shared__ __align__(16) unsigned char smem[];
  T* As = reinterpret_cast<T*>(smem);       // (kTileRows, kLd): first-layer rows, this chunk's channels
  T* Bs = As + kTileRows * L::kLd;          // (BN, kLd): W's rows (output columns), this chunk's channels
  float* stage = reinterpret_cast<float*>(smem);  // (kTileRows, kLdOut) after the last chunk
  __shared__ int64_t row_src[kTileRows];    // the gathered row of each tile row, -1 for none
  __shared__ float row_offset[kTileRows][3];

  const int tid = threadIdx.x, warp = tid / 32;
  const int64_t c0 = (blockIdx.x / col_tiles) * static_cast<int64_t>(centres_per_tile);
  const int n0 = (blockIdx.x % col_tiles) * BN;
  const int centres = static_cast<int>(m - c0 < centres_per_tile ? m - c0 : centres_per_tile);
  const int rows = centres * k;
  bool bad = false;
  for (int r = tid; r < kTileRows; r += L::kThreads) {
    int64_t src = -1;
    float o[3] = {0.f, 0.f, 0.f};
    if (r < rows) {
      const int64_t s = c0 * k + r;
      if (usable_row(idx[s], n, bad)) {
        src = idx[s];
        for (int d = 0; d < 3; ++d) o[d] = static_cast<float>(offset[3 * s + d]);
      }
    }
    row_src[r] = src;
    for (int d = 0; d < 3; ++d) row_offset[r][d] = o[d];
  }
  __syncthreads();

  // This thread's packs: A rows a_row0 + i * (kThreads / kPacksPerRow), B rows likewise, all at
  // channels k0 + 8 * pack_col of the chunk.
  const int pack_col = tid % L::kPacksPerRow, row_step = L::kThreads / L::kPacksPerRow, row0 = tid / L::kPacksPerRow;
  P ga[L::kAPacks], gb[L::kBPacks], w3[3];
  auto load_chunk = [&](int k0) {
    const int ch = k0 + 8 * pack_col;
    const bool in = ch < K;
#pragma unroll
    for (int i = 0; i < L::kAPacks; ++i) {
      const int64_t src = row_src[row0 + i * row_step];
      if (in && src >= 0) ga[i] = *reinterpret_cast<const P*>(g + src * K + ch);
    }
#pragma unroll
    for (int d = 0; d < 3; ++d)
      if (in) w3[d] = *reinterpret_cast<const P*>(wt + d * K + ch);
#pragma unroll
    for (int i = 0; i < L::kBPacks; ++i) {
      const int col = n0 + row0 + i * row_step;
      P v;
#pragma unroll
      for (int e = 0; e < 8; ++e) v.v[e] = T(0);
      if (in && col < N) v = *reinterpret_cast<const P*>(weight + static_cast<int64_t>(col) * K + ch);
      gb[i] = v;
    }
  };
  auto store_chunk = [&](int k0) {
    const bool in = k0 + 8 * pack_col < K;
#pragma unroll
    for (int i = 0; i < L::kAPacks; ++i) {
      const int r = row0 + i * row_step;
      P v;
      if (in && row_src[r] >= 0) {
        const float o0 = row_offset[r][0], o1 = row_offset[r][1], o2 = row_offset[r][2];
#pragma unroll
        for (int e = 0; e < 8; ++e) {
          const float lin = o0 * static_cast<float>(w3[0].v[e]) + o1 * static_cast<float>(w3[1].v[e]) +
                            o2 * static_cast<float>(w3[2].v[e]);
          const float value = static_cast<float>(ga[i].v[e]) + lin;
          v.v[e] = static_cast<T>(value < 0.f ? 0.f : value);  // relu keeping NaN
        }
      } else {
#pragma unroll
        for (int e = 0; e < 8; ++e) v.v[e] = T(0);
      }
      *reinterpret_cast<P*>(As + r * L::kLd + 8 * pack_col) = v;
    }
#pragma unroll
    for (int i = 0; i < L::kBPacks; ++i)
      *reinterpret_cast<P*>(Bs + (row0 + i * row_step) * L::kLd + 8 * pack_col) = gb[i];
  };

  const int warp_row = 32 * (warp % (kTileRows / 32)), warp_col = 32 * (warp / (kTileRows / 32));
  wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[2][2];
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < 2; ++j) wmma::fill_fragment(acc[i][j], 0.f);

  load_chunk(0);
  for (int k0 = 0; k0 < K; k0 += KC) {
    store_chunk(k0);
    __syncthreads();
    if (k0 + KC < K) load_chunk(k0 + KC);  // in flight during this chunk's products
#pragma unroll
    for (int kk = 0; kk < KC; kk += 16) {
      wmma::fragment<wmma::matrix_a, 16, 16, 16, W, wmma::row_major> a[2];
      wmma::fragment<wmma::matrix_b, 16, 16, 16, W, wmma::col_major> b[2];
#pragma unroll
      for (int i = 0; i < 2; ++i) {
        wmma::load_matrix_sync(a[i], reinterpret_cast<const W*>(As + (warp_row + 16 * i) * L::kLd + kk), L::kLd);
        wmma::load_matrix_sync(b[i], reinterpret_cast<const W*>(Bs + (warp_col + 16 * i) * L::kLd + kk), L::kLd);
      }
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < 2; ++j) wmma::mma_sync(acc[i][j], a[i], b[j], acc[i][j]);
    }
    __syncthreads();  // the next chunk overwrites the operands
  }
#pragma unroll
  for (int i = 0; i < 2; ++i)
#pragma unroll
    for (int j = 0; j < 2; ++j)
      wmma::store_matrix_sync(stage + (warp_row + 16 * i) * L::kLdOut + warp_col + 16 * j, acc[i][j], L::kLdOut,
                              wmma::mem_row_major);
  __syncthreads();

  for (int e = tid; e < centres * BN; e += L::kThreads) {
    const int c = e / BN, col = e % BN;
    if (n0 + col >= N) continue;
    const float* column = stage + c * k * L::kLdOut + col;
    float v = column[0];
    for (int j = 1; j < k; ++j) v = max_nan(v, column[j * L::kLdOut]);
    v += static_cast<float>(bias[n0 + col]);
    out[(c0 + c) * N + n0 + col] = static_cast<T>(v < 0.f ? 0.f : v);
  }
  assert_rows_in_range(bad);
#endif
}

template <typename T, int BN, int KC>
bool launch(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& offset, const at::Tensor& wt,
            const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out) {
  using L = Tile<BN, KC>;
  auto kernel = pnconv_pool_kernel<T, BN, KC>;
  cudaFuncAttributes attributes;
  C10_CUDA_CHECK(cudaFuncGetAttributes(&attributes, kernel));
  if (attributes.ptxVersion < 80) return false;  // built for an older target only: an empty body
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(L::kSmem)));
  const int64_t m = idx.size(0);
  const int k = static_cast<int>(idx.size(1)), K = static_cast<int>(g.size(1)), N = static_cast<int>(weight.size(0));
  const int centres_per_tile = kTileRows / k, col_tiles = (N + BN - 1) / BN;
  const int64_t blocks = (m + centres_per_tile - 1) / centres_per_tile * col_tiles;
  if (blocks > INT_MAX) return false;
  kernel<<<static_cast<unsigned>(blocks), L::kThreads, L::kSmem, c10::cuda::getCurrentCUDAStream()>>>(
      g.const_data_ptr<T>(), idx.const_data_ptr<int64_t>(), offset.const_data_ptr<T>(), wt.const_data_ptr<T>(),
      weight.const_data_ptr<T>(), bias.const_data_ptr<T>(), out.mutable_data_ptr<T>(), g.size(0), m, k, K, N,
      centres_per_tile, col_tiles);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return true;
}

// Whether the kernel takes these inputs (else the three steps do).
bool fused_fits(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& weight) {
  const auto dt = g.scalar_type();
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  const int64_t k = idx.size(1), K = g.size(1);
  if (k < 1 || k > kTileRows || K % 8 != 0 || K > INT_MAX || weight.size(0) > INT_MAX) return false;
  if (!packs_fit<at::Half>(K, {g.const_data_ptr(), weight.const_data_ptr()})) return false;
  int device = 0, major = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&major, cudaDevAttrComputeCapabilityMajor, device));
  return major >= 8;
}

at::Tensor pnconv_pool_cuda(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& offset,
                            const at::Tensor& w_offset, const at::Tensor& weight, const at::Tensor& bias) {
  check_pnconv_pool(g, idx, offset, w_offset, weight, bias);
  const c10::cuda::CUDAGuard guard(g.device());
  at::Tensor out = at::empty({idx.size(0), weight.size(0)}, g.options());
  if (out.numel() == 0) return out;
  bool done = false;
  if (fused_fits(g, idx, weight)) {
    const at::Tensor wt = w_offset.t().contiguous();  // (3, C_in): channel packs of each offset column
    AT_DISPATCH_REDUCED_FLOATING_TYPES(g.scalar_type(), "pnconv_pool_cuda", [&] {
      done = weight.size(0) <= 64 ? launch<scalar_t, 64, 32>(g, idx, offset, wt, weight, bias, out)
                                  : launch<scalar_t, 128, 64>(g, idx, offset, wt, weight, bias, out);
    });
  }
  if (!done) pnconv_pool_steps(g, idx, offset, w_offset, weight, bias, out);
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) { m.impl("pnconv_pool", &cuda::pnconv_pool_cuda); }

}  // namespace msecnet

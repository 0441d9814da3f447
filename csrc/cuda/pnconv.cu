// The eval-mode PN-conv after its hoisted product, in one kernel (pnconv_pool, csrc/msecnet.cpp):
// relu(max_j relu(g[idx_ij] + offset_ij W_o^T) W^T + b). The (m, k, C) rows of the first layer and
// of the second never reach global memory, where gather_offset_linear, a GEMM and amax would write
// and read each of them once.
//
// A block owns whole centres, 128 / k of them (<= 128 (centre, neighbour) rows). It gathers their
// g rows with every channel into shared memory at once (asynchronous copies, all in flight together),
// turns them into the first layer's rows in place (plus the offset product, through relu), then walks
// the output in 64-column tiles: W's 64 x 64 chunks stream through a double buffer (the next chunk's
// copy in flight during this chunk's products, WMMA 16x16x16 on tensor cores, fp32 accumulators,
// 32 x 32 of the tile per warp); after a tile's last chunk its accumulators go to shared memory and
// each output is the max over its centre's k rows, plus the bias, through relu, rounded once.
//
// float16 / bfloat16 with C_in % 8 == 0 and C_in <= 256 (the first layer's rows must fit in shared
// memory; wider layers are GEMM-bound, where cuBLAS wins), 16-byte aligned tensors, k <= 128 and
// sm_80 or newer take the kernel; everything else takes the three steps (pnconv_pool_steps in
// gather_common.h).
#include <cuda_pipeline.h>
#include <mma.h>
#include <torch/library.h>

#include <climits>

#include "cuda/gather_vec.cuh"

namespace msecnet {
namespace cuda {
namespace {

constexpr int kTileRows = 128;    // (centre, neighbour) rows of a block
constexpr int kChunk = 64;        // input channels per chunk of W
constexpr int kMaxChannels = 256; // C_in that the kernel takes
constexpr int kWarps = 8, kThreads = 32 * kWarps;
constexpr int kPad = 8;           // elements of padding per shared row: fragment loads spread over banks
constexpr int kLdB = kChunk + kPad;

template <typename T> struct WmmaType;
template <> struct WmmaType<at::Half> { using type = __half; };
template <> struct WmmaType<at::BFloat16> { using type = __nv_bfloat16; };

// A pass over W makes COLS output columns: the 8 warps split the 128 x COLS tile into 32-column
// strips of 16 * FRAGS rows each.
template <int COLS>
struct Cols {
  static constexpr int kFrags = COLS / 32;  // 16-row fragments of a warp (2 for 64 columns, 1 for 32)
  static constexpr int kWarpRows = 16 * kFrags, kRowWarps = kTileRows / kWarpRows;
  static constexpr int kLdStage = COLS + 4;
  static_assert(kRowWarps * (COLS / 32) == kWarps, "the warps cover the tile");
};

// Shared memory of a block for C_in rounded up to 16 (kc): the first-layer rows, two W chunks, the
// staged accumulators of a column tile.
template <int COLS>
struct Layout {
  int ld_a;
  size_t a_bytes, b_bytes, stage_bytes;
  C10_HOST_DEVICE explicit Layout(int kc)
      : ld_a(kc + kPad), a_bytes(size_t(kTileRows) * ld_a * 2), b_bytes(size_t(2) * COLS * kLdB * 2),
        stage_bytes(size_t(kTileRows) * Cols<COLS>::kLdStage * 4) {}
  C10_HOST_DEVICE size_t total() const { return a_bytes + b_bytes + stage_bytes; }
};

// max that keeps NaN, as amax does.
__device__ __forceinline__ float max_nan(float a, float b) { return (a > b || a != a) ? a : b; }

template <typename T, int COLS>
__global__ void __launch_bounds__(kThreads) pnconv_pool_kernel(
    const T* __restrict__ g, const int64_t* __restrict__ idx, const T* __restrict__ offset,
    const T* __restrict__ wt, const T* __restrict__ weight, const T* __restrict__ bias, T* __restrict__ out,
    int64_t n, int64_t m, int k, int K, int N, int centres_per_tile) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  namespace wmma = nvcuda::wmma;
  using W = typename WmmaType<T>::type;
  using P = Pack<T, 8>;
  using C = Cols<COLS>;
  constexpr int kTileCols = COLS, kLdStage = C::kLdStage;
  const int kc = (K + 15) / 16 * 16;  // channels the products run over (zero-padded)
  const Layout<COLS> layout(kc);
  extern __shared__ __align__(16) unsigned char smem[];
  T* As = reinterpret_cast<T*>(smem);                                 // (kTileRows, ld_a)
  T* Bs = reinterpret_cast<T*>(smem + layout.a_bytes);                // 2 x (kTileCols, kLdB)
  float* stage = reinterpret_cast<float*>(smem + layout.a_bytes + layout.b_bytes);  // (kTileRows, kLdStage)
  __shared__ int64_t row_src[kTileRows];  // the gathered row of each tile row, -1 for none
  __shared__ float row_offset[kTileRows][3];

  const int tid = threadIdx.x, warp = tid / 32;
  const int64_t c0 = blockIdx.x * static_cast<int64_t>(centres_per_tile);
  const int centres = static_cast<int>(m - c0 < centres_per_tile ? m - c0 : centres_per_tile);
  const int rows = centres * k;
  bool bad = false;
  for (int r = tid; r < kTileRows; r += kThreads) {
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

  // The rows' g values, zeros where there is no row or channel.
  const int a_packs = kc / 8;
  for (int p = tid; p < kTileRows * a_packs; p += kThreads) {
    const int r = p / a_packs, ch = 8 * (p % a_packs);
    T* dst = As + r * layout.ld_a + ch;
    if (row_src[r] >= 0 && ch < K) {
      __pipeline_memcpy_async(dst, g + row_src[r] * K + ch, 16);
    } else {
      P zero;
#pragma unroll
      for (int e = 0; e < 8; ++e) zero.v[e] = T(0);
      *reinterpret_cast<P*>(dst) = zero;
    }
  }
  // Step s of the walk over W: column tile s / chunks, channels kChunk * (s % chunks).
  const int chunks = (kc + kChunk - 1) / kChunk, col_tiles = (N + kTileCols - 1) / kTileCols;
  const int steps = chunks * col_tiles;
  auto load_w = [&](int s) {
    const int n0 = kTileCols * (s / chunks), k0 = kChunk * (s % chunks);
    T* buf = Bs + (s & 1) * kTileCols * kLdB;
    for (int p = tid; p < kTileCols * (kChunk / 8); p += kThreads) {
      const int col = p / (kChunk / 8), ch = k0 + 8 * (p % (kChunk / 8));
      T* dst = buf + col * kLdB + ch - k0;
      if (n0 + col < N && ch < K) {
        __pipeline_memcpy_async(dst, weight + static_cast<int64_t>(n0 + col) * K + ch, 16);
      } else {
        P zero;
#pragma unroll
        for (int e = 0; e < 8; ++e) zero.v[e] = T(0);
        *reinterpret_cast<P*>(dst) = zero;
      }
    }
  };
  load_w(0);
  __pipeline_commit();
  __pipeline_wait_prior(0);
  __syncthreads();

  // In place: the first layer's rows, relu(g + offset W_o^T).
  for (int p = tid; p < kTileRows * a_packs; p += kThreads) {
    const int r = p / a_packs, ch = 8 * (p % a_packs);
    if (row_src[r] < 0 || ch >= K) continue;
    P* v = reinterpret_cast<P*>(As + r * layout.ld_a + ch);
    const P w0 = *reinterpret_cast<const P*>(wt + ch), w1 = *reinterpret_cast<const P*>(wt + K + ch),
            w2 = *reinterpret_cast<const P*>(wt + 2 * K + ch);
    const float o0 = row_offset[r][0], o1 = row_offset[r][1], o2 = row_offset[r][2];
    P h = *v;
#pragma unroll
    for (int e = 0; e < 8; ++e) {
      const float lin = o0 * static_cast<float>(w0.v[e]) + o1 * static_cast<float>(w1.v[e]) +
                        o2 * static_cast<float>(w2.v[e]);
      const float value = static_cast<float>(h.v[e]) + lin;
      h.v[e] = static_cast<T>(value < 0.f ? 0.f : value);  // relu keeping NaN
    }
    *v = h;
  }
  __syncthreads();

  const int warp_row = C::kWarpRows * (warp % C::kRowWarps), warp_col = 32 * (warp / C::kRowWarps);
  wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[C::kFrags][2];
#pragma unroll
  for (int i = 0; i < C::kFrags; ++i)
#pragma unroll
    for (int j = 0; j < 2; ++j) wmma::fill_fragment(acc[i][j], 0.f);
  for (int s = 0; s < steps; ++s) {
    if (s + 1 < steps) load_w(s + 1);  // in flight during this step's products
    __pipeline_commit();
    __pipeline_wait_prior(1);
    __syncthreads();
    const T* buf = Bs + (s & 1) * kTileCols * kLdB;
    const int k0 = kChunk * (s % chunks), width = min(kChunk, kc - k0);
    for (int kk = 0; kk < width; kk += 16) {
      wmma::fragment<wmma::matrix_a, 16, 16, 16, W, wmma::row_major> a[C::kFrags];
      wmma::fragment<wmma::matrix_b, 16, 16, 16, W, wmma::col_major> b[2];
#pragma unroll
      for (int i = 0; i < C::kFrags; ++i)
        wmma::load_matrix_sync(a[i], reinterpret_cast<const W*>(As + (warp_row + 16 * i) * layout.ld_a + k0 + kk),
                               layout.ld_a);
#pragma unroll
      for (int j = 0; j < 2; ++j)
        wmma::load_matrix_sync(b[j], reinterpret_cast<const W*>(buf + (warp_col + 16 * j) * kLdB + kk), kLdB);
#pragma unroll
      for (int i = 0; i < C::kFrags; ++i)
#pragma unroll
        for (int j = 0; j < 2; ++j) wmma::mma_sync(acc[i][j], a[i], b[j], acc[i][j]);
    }
    if (s % chunks == chunks - 1) {  // the column tile is complete: pool it
      const int n0 = kTileCols * (s / chunks);
#pragma unroll
      for (int i = 0; i < C::kFrags; ++i)
#pragma unroll
        for (int j = 0; j < 2; ++j) {
          wmma::store_matrix_sync(stage + (warp_row + 16 * i) * kLdStage + warp_col + 16 * j, acc[i][j], kLdStage,
                                  wmma::mem_row_major);
          wmma::fill_fragment(acc[i][j], 0.f);
        }
      __syncthreads();
      for (int e = tid; e < centres * kTileCols; e += kThreads) {
        const int c = e / kTileCols, col = e % kTileCols;
        if (n0 + col >= N) continue;
        const float* column = stage + c * k * kLdStage + col;
        float v = column[0];
        for (int j = 1; j < k; ++j) v = max_nan(v, column[j * kLdStage]);
        v += static_cast<float>(bias[n0 + col]);
        out[(c0 + c) * N + n0 + col] = static_cast<T>(v < 0.f ? 0.f : v);
      }
    }
    __syncthreads();  // the next step's copy overwrites this step's buffer; the stage is read
  }
  assert_rows_in_range(bad);
#endif
}

template <typename T, int COLS>
bool launch(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& offset, const at::Tensor& wt,
            const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out) {
  auto kernel = pnconv_pool_kernel<T, COLS>;
  cudaFuncAttributes attributes;
  C10_CUDA_CHECK(cudaFuncGetAttributes(&attributes, kernel));
  if (attributes.ptxVersion < 80) return false;  // built for an older target only: an empty body
  const int64_t m = idx.size(0);
  const int k = static_cast<int>(idx.size(1)), K = static_cast<int>(g.size(1)), N = static_cast<int>(weight.size(0));
  const int centres_per_tile = kTileRows / k;
  const int64_t blocks = (m + centres_per_tile - 1) / centres_per_tile;
  if (blocks > INT_MAX) return false;
  const size_t smem = Layout<COLS>((K + 15) / 16 * 16).total();
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem)));
  kernel<<<static_cast<unsigned>(blocks), kThreads, smem, c10::cuda::getCurrentCUDAStream()>>>(
      g.const_data_ptr<T>(), idx.const_data_ptr<int64_t>(), offset.const_data_ptr<T>(), wt.const_data_ptr<T>(),
      weight.const_data_ptr<T>(), bias.const_data_ptr<T>(), out.mutable_data_ptr<T>(), g.size(0), m, k, K, N,
      centres_per_tile);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return true;
}

// Whether two blocks of COLS-column passes fit an SM's shared memory at C_in = K: the next block's
// gather then overlaps this one's products. 64 columns reuse each fragment more, 32 halve the stage.
template <int COLS>
bool two_blocks_fit(int64_t K) {
  int device = 0, per_sm = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&per_sm, cudaDevAttrMaxSharedMemoryPerMultiprocessor, device));
  constexpr size_t kStatic = 4096;  // row_src, row_offset and the runtime's reserve, with slack
  return 2 * (Layout<COLS>(static_cast<int>((K + 15) / 16 * 16)).total() + kStatic) <= static_cast<size_t>(per_sm);
}

// Whether the kernel takes these inputs (else the three steps do).
bool fused_fits(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& weight) {
  const auto dt = g.scalar_type();
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  const int64_t k = idx.size(1), K = g.size(1);
  if (k < 1 || k > kTileRows || K % 8 != 0 || K > kMaxChannels || weight.size(0) > INT_MAX) return false;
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
      done = two_blocks_fit<64>(g.size(1)) ? launch<scalar_t, 64>(g, idx, offset, wt, weight, bias, out)
                                           : launch<scalar_t, 32>(g, idx, offset, wt, weight, bias, out);
    });
  }
  if (!done) pnconv_pool_steps(g, idx, offset, w_offset, weight, bias, out);
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) { m.impl("pnconv_pool", &cuda::pnconv_pool_cuda); }

}  // namespace msecnet

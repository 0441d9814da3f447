// The eval-mode PN-conv after its hoisted product, in one kernel (pnconv_pool, csrc/msecnet.cpp):
// relu(max_j relu(g[idx_ij] + offset_ij W_o^T) W^T + b). The (m, k, C) rows of the first layer and
// of the second never reach global memory, where gather_offset_linear, a GEMM and amax would write
// and read each of them once.
//
// Persistent blocks. Each copies W (C_out x C_in) into shared memory once, then takes tiles of whole
// centres, 64 / k of them (<= 64 (centre, neighbour) rows): it gathers the tile's g rows with every
// channel at once (asynchronous copies, all in flight together), turns them into the first layer's
// rows in place (plus the offset product, through relu), and multiplies them by W on tensor cores
// (WMMA 16x16x16, fp32 accumulators) in column passes of CT, each warp 32 rows x CT / 4 columns. A
// pass's accumulators go through shared memory, where each output is the max over its centre's k
// rows, plus the bias, through relu, rounded once. Every operand of the products is on chip: two
// earlier versions that streamed W's chunks from L2 per tile waited on them at every chunk and lost
// to the three steps (2026-12-21, tenth session).
//
// float16 / bfloat16 with C_in % 8 == 0, 16-byte aligned g and W, k <= 64, sm_80 or newer, and W plus
// a tile within the shared memory of a block (C_in = C_out = 256 takes 198 KB) take the kernel;
// everything else takes the three steps (pnconv_pool_steps in gather_common.h).
#include <cuda_pipeline.h>
#include <mma.h>
#include <torch/library.h>

#include <climits>

#include "cuda/gather_vec.cuh"

namespace msecnet {
namespace cuda {
namespace {

constexpr int kTileRows = 64;  // (centre, neighbour) rows of a tile
constexpr int kWarps = 8, kThreads = 32 * kWarps;  // 2 x 4 warps of 32 rows x CT / 4 columns
constexpr int kPad = 8;        // elements of padding per shared row: rows start 16 bytes apart mod 128

template <typename T> struct WmmaType;
template <> struct WmmaType<at::Half> { using type = __half; };
template <> struct WmmaType<at::BFloat16> { using type = __nv_bfloat16; };

// Shared memory of a block: W (rows padded to a multiple of CT), a tile's first-layer rows, and the
// staged accumulators of a column pass; C_in is rounded up to 16 (kc) with zero channels.
template <int CT>
struct Layout {
  int kc, ld, n_pad;
  size_t w_bytes, a_bytes, stage_bytes;
  static constexpr int kLdStage = CT + 4;
  C10_HOST_DEVICE Layout(int K, int N)
      : kc((K + 15) / 16 * 16), ld(kc + kPad), n_pad((N + CT - 1) / CT * CT), w_bytes(size_t(n_pad) * ld * 2),
        a_bytes(size_t(kTileRows) * ld * 2), stage_bytes(size_t(kTileRows) * kLdStage * 4) {}
  C10_HOST_DEVICE size_t total() const { return w_bytes + a_bytes + stage_bytes; }
};

// max that keeps NaN, as amax does.
__device__ __forceinline__ float max_nan(float a, float b) { return (a > b || a != a) ? a : b; }

template <typename T>
__device__ __forceinline__ void zero_pack(T* dst) {
  Pack<T, 8> zero;
#pragma unroll
  for (int e = 0; e < 8; ++e) zero.v[e] = T(0);
  *reinterpret_cast<Pack<T, 8>*>(dst) = zero;
}

template <typename T, int CT>
__global__ void __launch_bounds__(kThreads) pnconv_pool_kernel(
    const T* __restrict__ g, const int64_t* __restrict__ idx, const T* __restrict__ offset,
    const T* __restrict__ wt, const T* __restrict__ weight, const T* __restrict__ bias, T* __restrict__ out,
    int64_t n, int64_t m, int k, int K, int N, int centres_per_tile, int64_t tiles) {
#if defined(__CUDA_ARCH__) && __CUDA_ARCH__ >= 800
  namespace wmma = nvcuda::wmma;
  using W = typename WmmaType<T>::type;
  using P = Pack<T, 8>;
  constexpr int kColFrags = CT / 64;  // 16-column fragments of a warp
  const Layout<CT> layout(K, N);
  const int ld = layout.ld, packs = layout.kc / 8;
  extern __shared__ __align__(128) unsigned char smem[];
  T* Ws = reinterpret_cast<T*>(smem);                                                // (n_pad, ld)
  T* As = reinterpret_cast<T*>(smem + layout.w_bytes);                               // (kTileRows, ld)
  float* stage = reinterpret_cast<float*>(smem + layout.w_bytes + layout.a_bytes);  // (kTileRows, kLdStage)
  __shared__ int64_t row_src[kTileRows];  // the gathered row of each tile row, -1 for none
  __shared__ float row_offset[kTileRows][3];

  const int tid = threadIdx.x, warp = tid / 32;
  const int warp_row = 32 * (warp % 2), warp_col = (CT / 4) * (warp / 2);
  for (int p = tid; p < layout.n_pad * packs; p += kThreads) {  // W, waited for with the first tile's rows
    const int row = p / packs, ch = 8 * (p % packs);
    if (row < N && ch < K) __pipeline_memcpy_async(Ws + row * ld + ch, weight + static_cast<int64_t>(row) * K + ch, 16);
    else zero_pack(Ws + row * ld + ch);
  }
  __pipeline_commit();

  bool bad = false;
  for (int64_t tile = blockIdx.x; tile < tiles; tile += gridDim.x) {
    const int64_t c0 = tile * centres_per_tile;
    const int centres = static_cast<int>(m - c0 < centres_per_tile ? m - c0 : centres_per_tile);
    const int rows = centres * k;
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
    for (int p = tid; p < kTileRows * packs; p += kThreads) {  // the rows' g values, zeros where none
      const int r = p / packs, ch = 8 * (p % packs);
      if (row_src[r] >= 0 && ch < K) __pipeline_memcpy_async(As + r * ld + ch, g + row_src[r] * K + ch, 16);
      else zero_pack(As + r * ld + ch);
    }
    __pipeline_commit();
    __pipeline_wait_prior(0);
    __syncthreads();
    for (int p = tid; p < kTileRows * packs; p += kThreads) {  // in place: relu(g + offset W_o^T)
      const int r = p / packs, ch = 8 * (p % packs);
      if (row_src[r] < 0 || ch >= K) continue;
      P* v = reinterpret_cast<P*>(As + r * ld + ch);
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

    for (int n0 = 0; n0 < layout.n_pad; n0 += CT) {
      wmma::fragment<wmma::accumulator, 16, 16, 16, float> acc[2][kColFrags];
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < kColFrags; ++j) wmma::fill_fragment(acc[i][j], 0.f);
      for (int kk = 0; kk < layout.kc; kk += 16) {
        wmma::fragment<wmma::matrix_a, 16, 16, 16, W, wmma::row_major> a[2];
        wmma::fragment<wmma::matrix_b, 16, 16, 16, W, wmma::col_major> b[kColFrags];
#pragma unroll
        for (int i = 0; i < 2; ++i)
          wmma::load_matrix_sync(a[i], reinterpret_cast<const W*>(As + (warp_row + 16 * i) * ld + kk), ld);
#pragma unroll
        for (int j = 0; j < kColFrags; ++j)
          wmma::load_matrix_sync(b[j], reinterpret_cast<const W*>(Ws + (n0 + warp_col + 16 * j) * ld + kk), ld);
#pragma unroll
        for (int i = 0; i < 2; ++i)
#pragma unroll
          for (int j = 0; j < kColFrags; ++j) wmma::mma_sync(acc[i][j], a[i], b[j], acc[i][j]);
      }
#pragma unroll
      for (int i = 0; i < 2; ++i)
#pragma unroll
        for (int j = 0; j < kColFrags; ++j)
          wmma::store_matrix_sync(stage + (warp_row + 16 * i) * Layout<CT>::kLdStage + warp_col + 16 * j, acc[i][j],
                                  Layout<CT>::kLdStage, wmma::mem_row_major);
      __syncthreads();
      for (int e = tid; e < centres * CT; e += kThreads) {
        const int c = e / CT, col = e % CT;
        if (n0 + col >= N) continue;
        const float* column = stage + c * k * Layout<CT>::kLdStage + col;
        float v = column[0];
        for (int j = 1; j < k; ++j) v = max_nan(v, column[j * Layout<CT>::kLdStage]);
        v += static_cast<float>(bias[n0 + col]);
        out[(c0 + c) * N + n0 + col] = static_cast<T>(v < 0.f ? 0.f : v);
      }
      __syncthreads();  // the stage, the rows and row_src are rewritten next
    }
  }
  __pipeline_wait_prior(0);  // a block without a tile still owns W's copies
  assert_rows_in_range(bad);
#endif
}

// Launches the kernel with CT-column passes where W and a tile fit a block's shared memory;
// false where they do not, or where the build holds no kernel for this device.
template <typename T, int CT>
bool launch(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& offset, const at::Tensor& wt,
            const at::Tensor& weight, const at::Tensor& bias, at::Tensor& out) {
  auto kernel = pnconv_pool_kernel<T, CT>;
  cudaFuncAttributes attributes;
  C10_CUDA_CHECK(cudaFuncGetAttributes(&attributes, kernel));
  if (attributes.ptxVersion < 80) return false;  // built for an older target only: an empty body
  const int64_t m = idx.size(0);
  const int k = static_cast<int>(idx.size(1)), K = static_cast<int>(g.size(1)), N = static_cast<int>(weight.size(0));
  int device = 0, optin = 0, sms = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, device));
  C10_CUDA_CHECK(cudaDeviceGetAttribute(&sms, cudaDevAttrMultiProcessorCount, device));
  const size_t smem = Layout<CT>(K, N).total();
  if (smem + attributes.sharedSizeBytes > static_cast<size_t>(optin)) return false;
  C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem)));
  int per_sm = 0;
  C10_CUDA_CHECK(cudaOccupancyMaxActiveBlocksPerMultiprocessor(&per_sm, kernel, kThreads, smem));
  const int centres_per_tile = kTileRows / k;
  const int64_t tiles = (m + centres_per_tile - 1) / centres_per_tile;
  const int64_t blocks = std::min<int64_t>(tiles, int64_t(std::max(per_sm, 1)) * sms);
  kernel<<<static_cast<unsigned>(blocks), kThreads, smem, c10::cuda::getCurrentCUDAStream()>>>(
      g.const_data_ptr<T>(), idx.const_data_ptr<int64_t>(), offset.const_data_ptr<T>(), wt.const_data_ptr<T>(),
      weight.const_data_ptr<T>(), bias.const_data_ptr<T>(), out.mutable_data_ptr<T>(), g.size(0), m, k, K, N,
      centres_per_tile, tiles);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return true;
}

// Whether the kernel can take these inputs at all (else the three steps do).
bool fused_fits(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& weight) {
  const auto dt = g.scalar_type();
  if (dt != at::kHalf && dt != at::kBFloat16) return false;
  const int64_t k = idx.size(1), K = g.size(1);
  if (k < 1 || k > kTileRows || K % 8 != 0 || K > INT_MAX / 2 || weight.size(0) > INT_MAX / 2) return false;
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
      // 64-column passes for narrow layers (less padding), 128 for wide ones (each fragment reused more)
      done = weight.size(0) <= 64 ? launch<scalar_t, 64>(g, idx, offset, wt, weight, bias, out)
                                  : launch<scalar_t, 128>(g, idx, offset, wt, weight, bias, out);
    });
  }
  if (!done) pnconv_pool_steps(g, idx, offset, w_offset, weight, bias, out);
  return out;
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) { m.impl("pnconv_pool", &cuda::pnconv_pool_cuda); }

}  // namespace msecnet

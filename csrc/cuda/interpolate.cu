// CUDA kernels of the weighted gather out[i] = sum_j weight[i, j] * feat[idx[i, j]] (3-NN
// interpolation) and its deterministic backward pass (inverse map + per-slot warp dots).
#include <torch/library.h>

#include "cuda/gather_vec.cuh"

namespace msecnet {
namespace cuda {
namespace {

template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) interpolate_kernel(
    const T* __restrict__ feat, const int64_t* __restrict__ idx, const T* __restrict__ weight, T* __restrict__ out,
    int64_t m, int64_t k, int64_t n, int64_t packs) {
  using acc_t = at::opmath_type<T>;
  MSECNET_FOR_ROW_PACKS(i, pack, m, packs) {
    acc_t acc[VEC] = {};
    bool bad = false;
    for (int64_t j = 0; j < k; ++j) {
      const int64_t r = idx[i * k + j];
      if (!usable_row(r, n, bad)) continue;
      const acc_t w = static_cast<acc_t>(weight[i * k + j]);
      const Pack<T, VEC> f = load_pack<T, VEC>(feat + r * packs * VEC, pack);
#pragma unroll
      for (int e = 0; e < VEC; ++e) acc[e] += w * static_cast<acc_t>(f.v[e]);
    }
    Pack<T, VEC> o;
#pragma unroll
    for (int e = 0; e < VEC; ++e) o.v[e] = static_cast<T>(acc[e]);
    store_pack<T, VEC>(out + i * packs * VEC, pack, o);
    assert_rows_in_range(bad);
  }
}

// grad_weight[s] = <grad_out[s / k], feat[idx[s]]>: one warp per slot, 0 on empty slots.
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) weight_grad_kernel(
    const T* __restrict__ grad_out, const T* __restrict__ feat, const int64_t* __restrict__ idx,
    T* __restrict__ grad_weight, int64_t slots, int64_t k, int64_t n, int64_t packs) {
  using acc_t = at::opmath_type<T>;
  const int lane = threadIdx.x % 32;
  MSECNET_FOR_WARP_ITEMS(s, slots) {
    const int64_t r = idx[s];
    acc_t dot = 0;
    bool bad = false;
    if (usable_row(r, n, bad)) {
      const T* g = grad_out + (s / k) * packs * VEC;
      const T* f = feat + r * packs * VEC;
      for (int64_t pack = lane; pack < packs; pack += 32) {
        const Pack<T, VEC> gv = load_pack<T, VEC>(g, pack), fv = load_pack<T, VEC>(f, pack);
#pragma unroll
        for (int e = 0; e < VEC; ++e) dot += static_cast<acc_t>(gv.v[e]) * static_cast<acc_t>(fv.v[e]);
      }
      dot = warp_sum(dot);
    }
    if (lane == 0) grad_weight[s] = static_cast<T>(dot);
    assert_rows_in_range(bad);
  }
}

at::Tensor interpolate_cuda(const at::Tensor& feat, const at::Tensor& idx, const at::Tensor& weight) {
  check_interpolate(feat, idx, weight);
  const c10::cuda::CUDAGuard guard(feat.device());
  const int64_t n = feat.size(0), m = idx.size(0), k = idx.size(1), C = feat.size(1);
  at::Tensor out = at::empty({m, C}, feat.options());
  if (m == 0 || C == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, feat.scalar_type(), "interpolate_cuda", [&] {
    const scalar_t* F = feat.const_data_ptr<scalar_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    launch_rows<scalar_t>(m, C, {F, O}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      interpolate_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(
          F, idx.const_data_ptr<int64_t>(), weight.const_data_ptr<scalar_t>(), O, m, k, n, C / vec);
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> interpolate_backward_cuda(const at::Tensor& grad_out, const at::Tensor& feat,
                                                             const at::Tensor& idx, const at::Tensor& weight) {
  check_interpolate(feat, idx, weight);
  check_grad(grad_out, {idx.size(0), feat.size(1)}, feat);
  const c10::cuda::CUDAGuard guard(feat.device());
  const int64_t n = feat.size(0), k = idx.size(1), C = feat.size(1), slots = idx.numel();
  at::Tensor grad_feat = at::zeros_like(feat);
  at::Tensor grad_weight = at::zeros_like(weight);
  if (slots == 0 || C == 0) return {grad_feat, grad_weight};
  inverse_gather_sum(grad_out, weight, inverse_map(idx, n), grad_feat, k);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, feat.scalar_type(), "interpolate_backward_cuda", [&] {
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    const scalar_t* F = feat.const_data_ptr<scalar_t>();
    with_pack_width<scalar_t>(packs_fit<scalar_t>(C, {G, F}), [&](auto width) {
      constexpr int VEC = decltype(width)::value;
      weight_grad_kernel<scalar_t, VEC><<<warp_blocks(slots), kThreads, 0, c10::cuda::getCurrentCUDAStream()>>>(
          G, F, idx.const_data_ptr<int64_t>(), grad_weight.mutable_data_ptr<scalar_t>(), slots, k, n, C / VEC);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {grad_feat, grad_weight};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) {
  m.impl("interpolate", &cuda::interpolate_cuda);
  m.impl("interpolate_backward", &cuda::interpolate_backward_cuda);
}

}  // namespace msecnet

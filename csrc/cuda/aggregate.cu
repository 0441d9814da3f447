// CUDA kernels of the fused neighbour aggregations (edge_relu_mean, gather_max, neighbour_max,
// gather_offset_linear) and their deterministic backward passes: scatters go through the inverse
// map (gather_vec.cuh), reductions through fixed per-block partial sums and a second pass.
#include <torch/library.h>

#include "cuda/gather_vec.cuh"

namespace msecnet {
namespace cuda {
namespace {

// relu that keeps NaN visible (torch.relu(nan) = nan), as the CPU kernel.
template <typename acc_t>
__device__ __forceinline__ acc_t relu(acc_t d) {
  return d < acc_t(0) ? acc_t(0) : d;
}

// The adaptive Laplacian: reads u[i] and its neighbours' rows once per pack (neighbours of one patch
// stay in L2), writes out[i] once; the (n, k, C) differences never exist. With `larger` (training)
// it also stores how many neighbours exceed u[i] per channel, which spares the backward a gather.
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) edge_relu_mean_kernel(
    const T* __restrict__ u, const int64_t* __restrict__ idx, T* __restrict__ out, uint8_t* __restrict__ larger,
    int64_t n, int64_t k, int64_t packs) {
  using acc_t = at::opmath_type<T>;
  MSECNET_FOR_ROW_PACKS(i, pack, n, packs) {
    const Pack<T, VEC> ui = load_pack<T, VEC>(u + i * packs * VEC, pack);
    acc_t acc[VEC] = {};
    Pack<uint8_t, VEC> above = {};
    int64_t count = 0;
    bool bad = false;
    for (int64_t j = 0; j < k; ++j) {
      const int64_t r = idx[i * k + j];
      if (!usable_row(r, n, bad)) continue;
      ++count;
      const Pack<T, VEC> ur = load_pack<T, VEC>(u + r * packs * VEC, pack);
#pragma unroll
      for (int e = 0; e < VEC; ++e) {
        const acc_t d = static_cast<acc_t>(ur.v[e]) - static_cast<acc_t>(ui.v[e]);
        acc[e] += relu(d);
        above.v[e] += d > acc_t(0);
      }
    }
    const acc_t denom = static_cast<acc_t>(count > 0 ? count : 1);
    Pack<T, VEC> o;
#pragma unroll
    for (int e = 0; e < VEC; ++e) o.v[e] = static_cast<T>(acc[e] / denom);
    store_pack<T, VEC>(out + i * packs * VEC, pack, o);
    if (larger) store_pack<uint8_t, VEC>(larger + i * packs * VEC, pack, above);
    assert_rows_in_range(bad);
  }
}

// grad_u[r] = -larger[r] g[r]  +  sum_{slots (i, j) -> r: u[r] > u[i]} g[i],  g[i] = grad_out[i] / count[i];
// the sum runs over the inverse map in a fixed order (source[p]: the row i of its p-th slot).
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) edge_relu_mean_backward_kernel(
    const T* __restrict__ grad_out, const T* __restrict__ u, const uint8_t* __restrict__ larger,
    const int64_t* __restrict__ counts, const int64_t* __restrict__ source, const int64_t* __restrict__ row_ptr,
    T* __restrict__ grad_u, int64_t n, int64_t packs) {
  using acc_t = at::opmath_type<T>;
  MSECNET_FOR_ROW_PACKS(r, pack, n, packs) {
    const int64_t row = r * packs * VEC;
    const Pack<T, VEC> ur = load_pack<T, VEC>(u + row, pack);
    const Pack<T, VEC> gr = load_pack<T, VEC>(grad_out + row, pack);
    const Pack<uint8_t, VEC> lr = load_pack<uint8_t, VEC>(larger + row, pack);
    const acc_t cr = static_cast<acc_t>(counts[r]);
    acc_t acc[VEC];
#pragma unroll
    for (int e = 0; e < VEC; ++e) acc[e] = -static_cast<acc_t>(gr.v[e]) / cr * static_cast<acc_t>(lr.v[e]);
    const int64_t end = row_ptr[r + 1];
    for (int64_t p = row_ptr[r]; p < end; ++p) {
      const int64_t i = source[p];
      const Pack<T, VEC> ui = load_pack<T, VEC>(u + i * packs * VEC, pack);
      const Pack<T, VEC> gi = load_pack<T, VEC>(grad_out + i * packs * VEC, pack);
      const acc_t inv_ci = acc_t(1) / static_cast<acc_t>(counts[i]);  // one division per slot, not per channel
#pragma unroll
      for (int e = 0; e < VEC; ++e) {
        if (static_cast<acc_t>(ur.v[e]) - static_cast<acc_t>(ui.v[e]) > acc_t(0))
          acc[e] += static_cast<acc_t>(gi.v[e]) * inv_ci;
      }
    }
    Pack<T, VEC> o;
#pragma unroll
    for (int e = 0; e < VEC; ++e) o.v[e] = static_cast<T>(acc[e]);
    store_pack<T, VEC>(grad_u + row, pack, o);
  }
}

// Max over valid neighbours; the first slot wins ties, NaN propagates; 0 and argmax -1 when none.
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) gather_max_kernel(
    const T* __restrict__ x, const int64_t* __restrict__ idx, T* __restrict__ values, int64_t* __restrict__ argmax,
    int64_t m, int64_t k, int64_t n, int64_t packs) {
  MSECNET_FOR_ROW_PACKS(i, pack, m, packs) {
    Pack<T, VEC> best;
    Pack<int64_t, VEC> arg;
#pragma unroll
    for (int e = 0; e < VEC; ++e) {
      best.v[e] = T(0);
      arg.v[e] = -1;
    }
    bool bad = false;
    for (int64_t j = 0; j < k; ++j) {
      const int64_t r = idx[i * k + j];
      if (!usable_row(r, n, bad)) continue;
      const Pack<T, VEC> v = load_pack<T, VEC>(x + r * packs * VEC, pack);
#pragma unroll
      for (int e = 0; e < VEC; ++e) {
        const float a = static_cast<float>(v.v[e]), b = static_cast<float>(best.v[e]);
        if (sizeof(T) == 8) {  // compare doubles as doubles
          const double ad = static_cast<double>(v.v[e]), bd = static_cast<double>(best.v[e]);
          if (arg.v[e] < 0 || ad > bd || (ad != ad && bd == bd)) { best.v[e] = v.v[e]; arg.v[e] = r; }
        } else if (arg.v[e] < 0 || a > b || (a != a && b == b)) {
          best.v[e] = v.v[e];
          arg.v[e] = r;
        }
      }
    }
    store_pack<T, VEC>(values + i * packs * VEC, pack, best);
    store_pack<int64_t, VEC>(argmax + i * packs * VEC, pack, arg);
    assert_rows_in_range(bad);
  }
}

// grad_x[r, c] = sum of grad_out[i, c] over the rows i whose max at channel c came from row r, in
// ascending i (the CPU kernel's order). The rows i that gathered r come from the inverse map of idx
// (m * k keys, not the m * C of argmax); a row that lists r twice has adjacent slots in the map and
// is visited once.
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) gather_max_backward_kernel(
    const T* __restrict__ grad_out, const int64_t* __restrict__ argmax, const int64_t* __restrict__ order,
    const int64_t* __restrict__ row_ptr, T* __restrict__ grad_x, int64_t n, int64_t k, int64_t packs) {
  using acc_t = at::opmath_type<T>;
  MSECNET_FOR_ROW_PACKS(r, pack, n, packs) {
    acc_t acc[VEC] = {};
    int64_t prev = -1;
    const int64_t end = row_ptr[r + 1];
    for (int64_t p = row_ptr[r]; p < end; ++p) {
      const int64_t i = order[p] / k;
      if (i == prev) continue;
      prev = i;
      const Pack<T, VEC> g = load_pack<T, VEC>(grad_out + i * packs * VEC, pack);
      const int64_t* a = argmax + (i * packs + pack) * VEC;
#pragma unroll
      for (int e = 0; e < VEC; ++e)
        if (a[e] == r) acc[e] += static_cast<acc_t>(g.v[e]);
    }
    Pack<T, VEC> o;
#pragma unroll
    for (int e = 0; e < VEC; ++e) o.v[e] = static_cast<T>(acc[e]);
    store_pack<T, VEC>(grad_x + r * packs * VEC, pack, o);
  }
}

// out[s] = g[idx[s]] + offset[s] @ weight.T (through relu with apply_relu), zero rows on empty slots.
// wt is weight.T (3, C).
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) gather_offset_linear_kernel(
    const T* __restrict__ g, const int64_t* __restrict__ idx, const T* __restrict__ offset, const T* __restrict__ wt,
    T* __restrict__ out, int64_t slots, int64_t n, int64_t packs, bool apply_relu) {
  using acc_t = at::opmath_type<T>;
  MSECNET_FOR_ROW_PACKS(s, pack, slots, packs) {
    const int64_t r = idx[s];
    bool bad = false;
    Pack<T, VEC> o;
    if (!usable_row(r, n, bad)) {
#pragma unroll
      for (int e = 0; e < VEC; ++e) o.v[e] = T(0);
    } else {
      const acc_t o0 = static_cast<acc_t>(offset[s * 3]), o1 = static_cast<acc_t>(offset[s * 3 + 1]),
                  o2 = static_cast<acc_t>(offset[s * 3 + 2]);
      const Pack<T, VEC> gr = load_pack<T, VEC>(g + r * packs * VEC, pack);
      const Pack<T, VEC> w0 = load_pack<T, VEC>(wt, pack), w1 = load_pack<T, VEC>(wt + packs * VEC, pack),
                         w2 = load_pack<T, VEC>(wt + 2 * packs * VEC, pack);
#pragma unroll
      for (int e = 0; e < VEC; ++e) {
        const acc_t lin = o0 * static_cast<acc_t>(w0.v[e]) + o1 * static_cast<acc_t>(w1.v[e]) +
                          o2 * static_cast<acc_t>(w2.v[e]);
        const acc_t value = static_cast<acc_t>(gr.v[e]) + lin;
        o.v[e] = static_cast<T>(apply_relu ? relu(value) : value);
      }
    }
    store_pack<T, VEC>(out + s * packs * VEC, pack, o);
    assert_rows_in_range(bad);
  }
}

// out[i] = max over the k slots of x[i] (through relu with apply_relu), NaN propagating. The slots'
// loads do not depend on each other or on the running max, so the unrolled loop keeps several
// 16-byte loads in flight per thread; no argmax is written (the backward finds it again).
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) neighbour_max_kernel(const T* __restrict__ x, T* __restrict__ out,
                                                                  int64_t m, int64_t k, int64_t packs,
                                                                  bool apply_relu) {
  using cmp_t = at::opmath_type<T>;  // exact: every value of T is one of cmp_t
  MSECNET_FOR_ROW_PACKS(i, pack, m, packs) {
    const T* row = x + i * k * packs * VEC;
    const Pack<T, VEC> first = load_pack<T, VEC>(row, pack);
    cmp_t best[VEC];
#pragma unroll
    for (int e = 0; e < VEC; ++e) best[e] = static_cast<cmp_t>(first.v[e]);
#pragma unroll 4
    for (int64_t j = 1; j < k; ++j) {
      const Pack<T, VEC> v = load_pack<T, VEC>(row + j * packs * VEC, pack);
#pragma unroll
      for (int e = 0; e < VEC; ++e) {
        const cmp_t a = static_cast<cmp_t>(v.v[e]);
        best[e] = (a > best[e]) | (a != a) ? a : best[e];  // a NaN wins and stays
      }
    }
    Pack<T, VEC> o;
#pragma unroll
    for (int e = 0; e < VEC; ++e) o.v[e] = static_cast<T>(apply_relu ? relu(best[e]) : best[e]);
    store_pack<T, VEC>(out + i * packs * VEC, pack, o);
  }
}

// grad_offset[s, d] = <grad_out[s], wt[d]> on valid slots (0 elsewhere): one warp per slot.
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) offset_grad_kernel(
    const T* __restrict__ grad_out, const int64_t* __restrict__ idx, const T* __restrict__ wt,
    T* __restrict__ grad_offset, int64_t slots, int64_t packs) {
  using acc_t = at::opmath_type<T>;
  const int lane = threadIdx.x % 32;
  MSECNET_FOR_WARP_ITEMS(s, slots) {
    acc_t d0 = 0, d1 = 0, d2 = 0;
    if (idx[s] >= 0) {
      for (int64_t pack = lane; pack < packs; pack += 32) {
        const Pack<T, VEC> gv = load_pack<T, VEC>(grad_out + s * packs * VEC, pack);
        const Pack<T, VEC> w0 = load_pack<T, VEC>(wt, pack), w1 = load_pack<T, VEC>(wt + packs * VEC, pack),
                           w2 = load_pack<T, VEC>(wt + 2 * packs * VEC, pack);
#pragma unroll
        for (int e = 0; e < VEC; ++e) {
          const acc_t gval = static_cast<acc_t>(gv.v[e]);
          d0 += gval * static_cast<acc_t>(w0.v[e]);
          d1 += gval * static_cast<acc_t>(w1.v[e]);
          d2 += gval * static_cast<acc_t>(w2.v[e]);
        }
      }
      d0 = warp_sum(d0);
      d1 = warp_sum(d1);
      d2 = warp_sum(d2);
    }
    if (lane == 0) {
      grad_offset[s * 3] = static_cast<T>(d0);
      grad_offset[s * 3 + 1] = static_cast<T>(d1);
      grad_offset[s * 3 + 2] = static_cast<T>(d2);
    }
  }
}

// grad_weight, first pass: block `chunk` sums grad_out[s, c] * offset[s, d] over its slots into
// partial[chunk, d, c] (acc_t). Threads are (pack, slot lane) tiles as in the row kernels, so a block
// reads whole grad_out rows; the lanes of a pack are then summed in lane order through shared
// memory. The result depends only on the sizes.
template <typename T, int VEC>
__global__ void __launch_bounds__(kThreads) weight_grad_partial_kernel(
    const T* __restrict__ grad_out, const int64_t* __restrict__ idx, const T* __restrict__ offset,
    at::opmath_type<T>* __restrict__ partial, int64_t slots, int64_t packs, int64_t chunk) {
  using acc_t = at::opmath_type<T>;
  __shared__ acc_t lanes[kThreads * 3 * VEC];
  const int64_t C = packs * VEC, first = blockIdx.x * chunk, last = std::min(slots, first + chunk);
  acc_t* mine = lanes + (threadIdx.y * blockDim.x + threadIdx.x) * 3 * VEC;
  for (int64_t p0 = 0; p0 < packs; p0 += blockDim.x) {  // the same trip count in every thread (barriers)
    const int64_t pack = p0 + threadIdx.x;
    const bool on = pack < packs;
    acc_t a[3][VEC] = {};
    for (int64_t s = first + threadIdx.y; on && s < last; s += blockDim.y) {
      if (idx[s] < 0) continue;
      const Pack<T, VEC> g = load_pack<T, VEC>(grad_out + s * C, pack);
#pragma unroll
      for (int d = 0; d < 3; ++d) {
        const acc_t o = static_cast<acc_t>(offset[s * 3 + d]);
#pragma unroll
        for (int e = 0; e < VEC; ++e) a[d][e] += static_cast<acc_t>(g.v[e]) * o;
      }
    }
#pragma unroll
    for (int d = 0; d < 3; ++d)
#pragma unroll
      for (int e = 0; e < VEC; ++e) mine[d * VEC + e] = a[d][e];
    __syncthreads();
    if (threadIdx.y == 0 && on) {
      for (int de = 0; de < 3 * VEC; ++de) {
        acc_t sum = 0;
        for (unsigned y = 0; y < blockDim.y; ++y) sum += lanes[(y * blockDim.x + threadIdx.x) * 3 * VEC + de];
        partial[(blockIdx.x * 3 + de / VEC) * C + pack * VEC + de % VEC] = sum;
      }
    }
    __syncthreads();
  }
}

// Second pass: grad_weight[c, d] = sum over chunks (in order) of partial[chunk, d, c].
template <typename T>
__global__ void __launch_bounds__(kThreads) weight_grad_reduce_kernel(
    const at::opmath_type<T>* __restrict__ partial, T* __restrict__ grad_weight, int64_t chunks, int64_t C) {
  using acc_t = at::opmath_type<T>;
  const int64_t e = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;  // e = d * C + c
  if (e >= 3 * C) return;
  acc_t acc = 0;
  for (int64_t chunk = 0; chunk < chunks; ++chunk) acc += partial[chunk * 3 * C + e];
  grad_weight[(e % C) * 3 + e / C] = static_cast<T>(acc);
}

unsigned flat_blocks(int64_t items) {
  return static_cast<unsigned>(std::clamp<int64_t>((items + kThreads - 1) / kThreads, 1, kMaxBlocks));
}

std::tuple<at::Tensor, at::Tensor> edge_relu_mean_cuda(const at::Tensor& u, const at::Tensor& idx, bool count_larger) {
  check_neighbourhoods(u, idx);
  const c10::cuda::CUDAGuard guard(u.device());
  const int64_t n = u.size(0), C = u.size(1), k = idx.size(1);
  at::Tensor out = at::empty_like(u);
  at::Tensor larger = larger_counts(u, idx, count_larger);
  if (n == 0 || C == 0) return {out, larger};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, u.scalar_type(), "edge_relu_mean_cuda", [&] {
    const scalar_t* U = u.const_data_ptr<scalar_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    uint8_t* L = count_larger ? larger.mutable_data_ptr<uint8_t>() : nullptr;
    launch_rows<scalar_t>(n, C, {U, O, L}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      edge_relu_mean_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(
          U, idx.const_data_ptr<int64_t>(), O, L, n, k, C / vec);
    });
  });
  return {out, larger};
}

at::Tensor edge_relu_mean_backward_cuda(const at::Tensor& grad_out, const at::Tensor& u, const at::Tensor& idx,
                                        const at::Tensor& larger) {
  check_neighbourhoods(u, idx);
  check_grad(grad_out, u.sizes(), u);
  check_larger(larger, u);
  const c10::cuda::CUDAGuard guard(u.device());
  const int64_t n = u.size(0), C = u.size(1), k = idx.size(1);
  at::Tensor grad_u = at::empty_like(u);
  if (n == 0 || C == 0) return grad_u;
  const InverseMap inv = inverse_map(idx, n);
  const at::Tensor source = source_rows(inv, k);
  const at::Tensor counts = valid_counts(idx);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, u.scalar_type(), "edge_relu_mean_backward_cuda", [&] {
    const scalar_t* U = u.const_data_ptr<scalar_t>();
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    const uint8_t* L = larger.const_data_ptr<uint8_t>();
    scalar_t* GU = grad_u.mutable_data_ptr<scalar_t>();
    launch_rows<scalar_t>(n, C, {U, G, GU, L}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      edge_relu_mean_backward_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(
          G, U, L, counts.const_data_ptr<int64_t>(), source.const_data_ptr<int64_t>(),
          inv.row_ptr.const_data_ptr<int64_t>(), GU, n, C / vec);
    });
  });
  return grad_u;
}

std::tuple<at::Tensor, at::Tensor> gather_max_cuda(const at::Tensor& x, const at::Tensor& idx) {
  check_features(x, "x");
  check_index(idx, x);
  const c10::cuda::CUDAGuard guard(x.device());
  const int64_t n = x.size(0), m = idx.size(0), k = idx.size(1), C = x.size(1);
  at::Tensor values = at::empty({m, C}, x.options());
  at::Tensor argmax = at::empty({m, C}, idx.options());
  if (m == 0 || C == 0) return {values, argmax};
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "gather_max_cuda", [&] {
    const scalar_t* X = x.const_data_ptr<scalar_t>();
    scalar_t* V = values.mutable_data_ptr<scalar_t>();
    int64_t* A = argmax.mutable_data_ptr<int64_t>();
    launch_rows<scalar_t>(m, C, {X, V, A}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      gather_max_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(
          X, idx.const_data_ptr<int64_t>(), V, A, m, k, n, C / vec);
    });
  });
  return {values, argmax};
}

at::Tensor gather_max_backward_cuda(const at::Tensor& grad_out, const at::Tensor& argmax, const at::Tensor& idx,
                                    int64_t num_rows) {
  check_gather_max_backward(grad_out, argmax, idx, num_rows);
  const c10::cuda::CUDAGuard guard(grad_out.device());
  const int64_t C = grad_out.size(1), k = idx.size(1);
  at::Tensor grad_x = at::empty({num_rows, C}, grad_out.options());
  if (grad_x.numel() == 0) return grad_x;
  const InverseMap inv = inverse_map(idx, num_rows);
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(), "gather_max_backward_cuda", [&] {
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    scalar_t* GX = grad_x.mutable_data_ptr<scalar_t>();
    launch_rows<scalar_t>(num_rows, C, {G, GX}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      gather_max_backward_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(
          G, argmax.const_data_ptr<int64_t>(), inv.order.const_data_ptr<int64_t>(), inv.row_ptr.const_data_ptr<int64_t>(),
          GX, num_rows, k, C / vec);
    });
  });
  return grad_x;
}

at::Tensor gather_offset_linear_cuda(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& offset,
                                     const at::Tensor& weight, bool apply_relu) {
  check_features(g, "g");
  check_offset_linear(idx, offset, weight, g.size(1), g, "g");
  const c10::cuda::CUDAGuard guard(g.device());
  const int64_t n = g.size(0), m = idx.size(0), k = idx.size(1), C = g.size(1), slots = m * k;
  at::Tensor out = at::empty({m, k, C}, g.options());
  if (slots == 0 || C == 0) return out;
  const at::Tensor wt = weight.t().contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, g.scalar_type(), "gather_offset_linear_cuda", [&] {
    const scalar_t* Gf = g.const_data_ptr<scalar_t>();
    const scalar_t* W = wt.const_data_ptr<scalar_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    launch_rows<scalar_t>(slots, C, {Gf, W, O}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      gather_offset_linear_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(
          Gf, idx.const_data_ptr<int64_t>(), offset.const_data_ptr<scalar_t>(), W, O, slots, n, C / vec, apply_relu);
    });
  });
  return out;
}

at::Tensor neighbour_max_cuda(const at::Tensor& x, bool apply_relu) {
  check_neighbour_max(x);
  const c10::cuda::CUDAGuard guard(x.device());
  const int64_t m = x.size(0), k = x.size(1), C = x.size(2);
  at::Tensor out = at::empty({m, C}, x.options());
  if (m == 0 || C == 0) return out;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x.scalar_type(), "neighbour_max_cuda", [&] {
    const scalar_t* X = x.const_data_ptr<scalar_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    launch_rows<scalar_t>(m, C, {X, O}, [&](auto vec, dim3 grid, dim3 block, cudaStream_t stream) {
      neighbour_max_kernel<scalar_t, decltype(vec)::value><<<grid, block, 0, stream>>>(X, O, m, k, C / vec, apply_relu);
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> gather_offset_linear_backward_cuda(
    const at::Tensor& grad_out, const at::Tensor& idx, const at::Tensor& offset, const at::Tensor& weight,
    int64_t num_rows) {
  check_offset_linear_backward(grad_out, idx, offset, weight, num_rows);
  const c10::cuda::CUDAGuard guard(grad_out.device());
  const int64_t k = idx.size(1), C = weight.size(0), slots = idx.numel();
  at::Tensor grad_g = at::zeros({num_rows, C}, grad_out.options());
  at::Tensor grad_offset = at::zeros_like(offset);
  at::Tensor grad_weight = at::zeros_like(weight);
  if (slots == 0 || C == 0) return {grad_g, grad_offset, grad_weight};
  inverse_gather_sum(grad_out.view({slots, C}), at::Tensor(), inverse_map(idx, num_rows), grad_g, 1);
  // At most 512 chunks of at least 64 slots: partials stay small (<= 512 x 3 x C) and each block
  // has enough slots to amortise its start.
  const int64_t chunk = std::max<int64_t>(64, (slots + 511) / 512);
  const int64_t chunks = (slots + chunk - 1) / chunk;
  const at::Tensor wt = weight.t().contiguous();
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, grad_out.scalar_type(),
                                  "gather_offset_linear_backward_cuda", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    const scalar_t* W = wt.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
    at::Tensor partial = at::empty({chunks, 3, C}, grad_out.options().dtype(c10::CppTypeToScalarType<acc_t>::value));
    with_pack_width<scalar_t>(packs_fit<scalar_t>(C, {G, W}), [&](auto width) {
      constexpr int VEC = decltype(width)::value;
      offset_grad_kernel<scalar_t, VEC><<<warp_blocks(slots), kThreads, 0, stream>>>(
          G, I, W, grad_offset.mutable_data_ptr<scalar_t>(), slots, C / VEC);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      weight_grad_partial_kernel<scalar_t, VEC><<<static_cast<unsigned>(chunks), row_tiles(1, C / VEC).block, 0, stream>>>(
          G, I, offset.const_data_ptr<scalar_t>(), partial.mutable_data_ptr<acc_t>(), slots, C / VEC, chunk);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
    weight_grad_reduce_kernel<scalar_t><<<flat_blocks(3 * C), kThreads, 0, stream>>>(
        partial.const_data_ptr<acc_t>(), grad_weight.mutable_data_ptr<scalar_t>(), chunks, C);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_g, grad_offset, grad_weight};
}

}  // namespace
}  // namespace cuda

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) {
  m.impl("edge_relu_mean", &cuda::edge_relu_mean_cuda);
  m.impl("edge_relu_mean_backward", &cuda::edge_relu_mean_backward_cuda);
  m.impl("gather_max", &cuda::gather_max_cuda);
  m.impl("gather_max_backward", &cuda::gather_max_backward_cuda);
  m.impl("neighbour_max", &cuda::neighbour_max_cuda);
  m.impl("gather_offset_linear", &cuda::gather_offset_linear_cuda);
  m.impl("gather_offset_linear_backward", &cuda::gather_offset_linear_backward_cuda);
}

}  // namespace msecnet

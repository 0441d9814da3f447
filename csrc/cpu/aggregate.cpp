// CPU kernels of the fused neighbour aggregations (edge_relu_mean, gather_max, neighbour_max,
// gather_offset_linear) and their deterministic backward passes. Threads split output rows
// (at::parallel_for); the inner loops run along contiguous channels so the compiler vectorises them.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "gather_common.h"

namespace msecnet {
namespace {

constexpr int64_t kRowGrain = 8;
// Slots per partial sum of grad_weight: fixed (not per thread) so the result does not depend on
// the number of threads.
constexpr int64_t kSlotChunk = 512;

// relu that keeps NaN visible (torch.relu(nan) = nan).
template <typename T>
inline T relu(T d) {
  return d < T(0) ? T(0) : d;
}

// value where d > 0, else 0. Both operands are read unconditionally, so the compiler turns the
// choice into a vector mask (a conditional load would keep the loop scalar).
template <typename scalar_t>
inline scalar_t select_positive(scalar_t d, scalar_t value) {
  return d > scalar_t(0) ? value : scalar_t(0);
}

std::tuple<at::Tensor, at::Tensor> edge_relu_mean_cpu(const at::Tensor& u, const at::Tensor& idx, bool count_larger) {
  check_neighbourhoods(u, idx);
  const int64_t n = u.size(0), C = u.size(1), k = idx.size(1);
  at::Tensor out = at::zeros_like(u);
  at::Tensor larger = larger_counts(u, idx, count_larger);
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "edge_relu_mean_cpu", [&] {
    const scalar_t* U = u.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    uint8_t* L = count_larger ? larger.mutable_data_ptr<uint8_t>() : nullptr;
    at::parallel_for(0, n, kRowGrain, [&](int64_t begin, int64_t end) {
      // counts of a row in scalar_t, so the counting loop vectorises like the sum, then uint8
      std::vector<scalar_t> above(L ? C : 0);
      scalar_t* __restrict a = above.data();
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t* __restrict ui = U + i * C;
        scalar_t* __restrict o = O + i * C;
        std::fill(above.begin(), above.end(), scalar_t(0));
        int64_t count = 0;
        for (int64_t j = 0; j < k; ++j) {
          const int64_t r = I[i * k + j];
          if (r < 0) continue;
          ++count;
          const scalar_t* __restrict ur = U + r * C;
          if (L) {
            for (int64_t c = 0; c < C; ++c) {
              const scalar_t d = ur[c] - ui[c];
              o[c] += relu(d);
              a[c] += select_positive(d, scalar_t(1));
            }
          } else {
            for (int64_t c = 0; c < C; ++c) o[c] += relu(ur[c] - ui[c]);
          }
        }
        const scalar_t denom = static_cast<scalar_t>(std::max<int64_t>(count, 1));
        for (int64_t c = 0; c < C; ++c) o[c] /= denom;
        if (L) std::copy(above.begin(), above.end(), L + i * C);
      }
    });
  });
  return {out, larger};
}

// d out_i / d u: +g_i on every neighbour j with u_j > u_i, -g_i on i itself for each such j, where
// g_i = grad_out_i / count_i. Row r's own (outgoing) terms come from the forward's counts, the
// incoming ones through the inverse map, in a fixed order.
at::Tensor edge_relu_mean_backward_cpu(const at::Tensor& grad_out, const at::Tensor& u, const at::Tensor& idx,
                                       const at::Tensor& larger) {
  check_neighbourhoods(u, idx);
  check_grad(grad_out, u.sizes(), u);
  check_larger(larger, u);
  const int64_t n = u.size(0), C = u.size(1), k = idx.size(1);
  at::Tensor grad_u = at::empty_like(u);  // every row is assigned below
  if (n == 0 || C == 0) return grad_u;
  const InverseMap inv = inverse_map(idx, n);
  // grad_out / count once per row: the incoming terms below read it k times per row.
  const at::Tensor scaled = grad_out / valid_counts(idx).unsqueeze(1).to(grad_out.scalar_type());
  AT_DISPATCH_FLOATING_TYPES(u.scalar_type(), "edge_relu_mean_backward_cpu", [&] {
    const scalar_t* U = u.const_data_ptr<scalar_t>();
    const scalar_t* G = scaled.const_data_ptr<scalar_t>();
    const uint8_t* L = larger.const_data_ptr<uint8_t>();
    const int64_t* order = inv.order.const_data_ptr<int64_t>();
    const int64_t* ptr = inv.row_ptr.const_data_ptr<int64_t>();
    scalar_t* GU = grad_u.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, n, kRowGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t* __restrict ur = U + r * C;
        const scalar_t* __restrict gr = G + r * C;
        const uint8_t* __restrict lr = L + r * C;
        scalar_t* __restrict acc = GU + r * C;
        // d/du_r of relu(u_q - u_r) over r's own neighbours q ...
        for (int64_t c = 0; c < C; ++c) acc[c] = -gr[c] * static_cast<scalar_t>(lr[c]);
        // ... and of relu(u_r - u_i) for every row i that has r as a neighbour (slot order).
        for (int64_t p = ptr[r]; p < ptr[r + 1]; ++p) {
          const int64_t i = order[p] / k;
          const scalar_t* __restrict ui = U + i * C;
          const scalar_t* __restrict gi = G + i * C;
          for (int64_t c = 0; c < C; ++c) acc[c] += select_positive(ur[c] - ui[c], gi[c]);
        }
      }
    });
  });
  return grad_u;
}

// Max over valid neighbours; the first slot wins ties, NaN propagates; 0 and argmax -1 when none.
std::tuple<at::Tensor, at::Tensor> gather_max_cpu(const at::Tensor& x, const at::Tensor& idx) {
  check_features(x, "x");
  check_index(idx, x);
  check_index_range(idx, x.size(0));
  const int64_t m = idx.size(0), k = idx.size(1), C = x.size(1);
  at::Tensor values = at::zeros({m, C}, x.options());
  at::Tensor argmax = at::full({m, C}, -1, idx.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "gather_max_cpu", [&] {
    const scalar_t* X = x.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    scalar_t* V = values.mutable_data_ptr<scalar_t>();
    int64_t* A = argmax.mutable_data_ptr<int64_t>();
    at::parallel_for(0, m, kRowGrain, [&](int64_t begin, int64_t end) {
      // The winning slot per channel as int32 beside the float values, so the compare-and-select
      // loop runs on vectors of one width; the rows are looked up once at the end.
      std::vector<int32_t> slot(C);
      for (int64_t i = begin; i < end; ++i) {
        scalar_t* __restrict v = V + i * C;
        int64_t* a = A + i * C;
        bool any = false;
        for (int64_t j = 0; j < k; ++j) {
          const int64_t r = I[i * k + j];
          if (r < 0) continue;
          const scalar_t* __restrict xr = X + r * C;
          if (!any) {
            std::copy(xr, xr + C, v);
            std::fill(slot.begin(), slot.end(), (int32_t)j);
            any = true;
            continue;
          }
          int32_t* __restrict s = slot.data();
          const int32_t jj = (int32_t)j;
          for (int64_t c = 0; c < C; ++c) {
            const scalar_t x = xr[c], cur = v[c];
            const bool take = (x > cur) | ((x != x) & (cur == cur));  // NaN wins, first NaN kept
            v[c] = take ? x : cur;
            s[c] = take ? jj : s[c];
          }
        }
        if (any)
          for (int64_t c = 0; c < C; ++c) a[c] = I[i * k + slot[c]];
      }
    });
  });
  return {values, argmax};
}

// out[i] = max over the k slots of x[i] (through relu with apply_relu), NaN propagating.
at::Tensor neighbour_max_cpu(const at::Tensor& x, bool apply_relu) {
  check_neighbour_max(x);
  const int64_t m = x.size(0), k = x.size(1), C = x.size(2);
  at::Tensor out = at::empty({m, C}, x.options());
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "neighbour_max_cpu", [&] {
    const scalar_t* X = x.const_data_ptr<scalar_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, m, kRowGrain, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        // A pass per slot over the output row (it stays in L1): this form vectorises, where
        // maxima kept in a register block, or two slots a pass, left the loop scalar.
        scalar_t* __restrict o = O + i * C;
        const scalar_t* row = X + i * k * C;
        std::copy(row, row + C, o);
        for (int64_t j = 1; j < k; ++j) {
          const scalar_t* __restrict xr = row + j * C;
          for (int64_t c = 0; c < C; ++c) {
            const scalar_t v = xr[c], cur = o[c];
            o[c] = (v > cur) | (v != v) ? v : cur;  // a NaN wins and stays
          }
        }
        if (apply_relu)
          for (int64_t c = 0; c < C; ++c) o[c] = relu(o[c]);
      }
    });
  });
  return out;
}

// Scatter through argmax without atomics: each thread owns a band of channels and walks the rows
// in ascending order, so every sum has a fixed order whatever the number of threads. idx is only
// checked here; the CUDA kernel needs it to invert the gather.
at::Tensor gather_max_backward_cpu(const at::Tensor& grad_out, const at::Tensor& argmax, const at::Tensor& idx,
                                   int64_t num_rows) {
  check_gather_max_backward(grad_out, argmax, idx, num_rows);
  const int64_t m = grad_out.size(0), C = grad_out.size(1);
  at::Tensor grad_x = at::zeros({num_rows, C}, grad_out.options());
  AT_DISPATCH_FLOATING_TYPES(grad_out.scalar_type(), "gather_max_backward_cpu", [&] {
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    const int64_t* A = argmax.const_data_ptr<int64_t>();
    scalar_t* GX = grad_x.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, C, 16, [&](int64_t c0, int64_t c1) {
      for (int64_t i = 0; i < m; ++i) {
        for (int64_t c = c0; c < c1; ++c) {
          const int64_t r = A[i * C + c];
          if (r >= 0) GX[r * C + c] += G[i * C + c];
        }
      }
    });
  });
  return grad_x;
}

at::Tensor gather_offset_linear_cpu(const at::Tensor& g, const at::Tensor& idx, const at::Tensor& offset,
                                    const at::Tensor& weight, bool apply_relu) {
  check_features(g, "g");
  check_offset_linear(idx, offset, weight, g.size(1), g, "g");
  check_index_range(idx, g.size(0));
  const int64_t m = idx.size(0), k = idx.size(1), C = g.size(1);
  at::Tensor out = at::empty({m, k, C}, g.options());
  const at::Tensor wt = weight.t().contiguous();  // (3, C): channel-contiguous rows for the inner loop
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "gather_offset_linear_cpu", [&] {
    const scalar_t* Gf = g.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    const scalar_t* Of = offset.const_data_ptr<scalar_t>();
    const scalar_t* W = wt.const_data_ptr<scalar_t>();
    scalar_t* Out = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, m * k, kRowGrain * 4, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) {
        scalar_t* o = Out + s * C;
        const int64_t r = I[s];
        if (r < 0) {
          std::fill(o, o + C, scalar_t(0));
          continue;
        }
        const scalar_t* gr = Gf + r * C;
        const scalar_t o0 = Of[s * 3], o1 = Of[s * 3 + 1], o2 = Of[s * 3 + 2];
        for (int64_t c = 0; c < C; ++c) o[c] = gr[c] + (o0 * W[c] + o1 * W[C + c] + o2 * W[2 * C + c]);
        if (apply_relu)
          for (int64_t c = 0; c < C; ++c) o[c] = relu(o[c]);
      }
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> gather_offset_linear_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& idx, const at::Tensor& offset, const at::Tensor& weight,
    int64_t num_rows) {
  check_offset_linear_backward(grad_out, idx, offset, weight, num_rows);
  check_index_range(idx, num_rows);
  const int64_t m = idx.size(0), k = idx.size(1), C = weight.size(0), slots = m * k;
  at::Tensor grad_g = at::zeros({num_rows, C}, grad_out.options());
  at::Tensor grad_offset = at::zeros_like(offset);
  const int64_t chunks = (slots + kSlotChunk - 1) / kSlotChunk;
  at::Tensor partial = at::zeros({chunks, 3, C}, grad_out.options());
  at::Tensor grad_weight = at::zeros({3, C}, grad_out.options());  // transposed to (C, 3) at the end
  const InverseMap inv = inverse_map(idx, num_rows);
  const at::Tensor wt = weight.t().contiguous();
  AT_DISPATCH_FLOATING_TYPES(grad_out.scalar_type(), "gather_offset_linear_backward_cpu", [&] {
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    const scalar_t* Of = offset.const_data_ptr<scalar_t>();
    const scalar_t* W = wt.const_data_ptr<scalar_t>();
    const int64_t* order = inv.order.const_data_ptr<int64_t>();
    const int64_t* ptr = inv.row_ptr.const_data_ptr<int64_t>();
    scalar_t* GG = grad_g.mutable_data_ptr<scalar_t>();
    scalar_t* GO = grad_offset.mutable_data_ptr<scalar_t>();
    scalar_t* P = partial.mutable_data_ptr<scalar_t>();
    // grad_g[r] = sum of grad_out over the slots that gathered row r.
    at::parallel_for(0, num_rows, kRowGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        scalar_t* acc = GG + r * C;
        for (int64_t p = ptr[r]; p < ptr[r + 1]; ++p) {
          const scalar_t* gs = G + order[p] * C;
          for (int64_t c = 0; c < C; ++c) acc[c] += gs[c];
        }
      }
    });
    // grad_offset[s] = weight.T @ grad_out[s] on valid slots; grad_weight partial sums per chunk.
    at::parallel_for(0, chunks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t chunk = begin; chunk < end; ++chunk) {
        scalar_t* p0 = P + chunk * 3 * C;
        for (int64_t s = chunk * kSlotChunk; s < std::min(slots, (chunk + 1) * kSlotChunk); ++s) {
          if (I[s] < 0) continue;
          const scalar_t* gs = G + s * C;
          scalar_t d0 = 0, d1 = 0, d2 = 0;
          for (int64_t c = 0; c < C; ++c) {
            d0 += gs[c] * W[c];
            d1 += gs[c] * W[C + c];
            d2 += gs[c] * W[2 * C + c];
          }
          GO[s * 3] = d0;
          GO[s * 3 + 1] = d1;
          GO[s * 3 + 2] = d2;
          for (int64_t d = 0; d < 3; ++d) {
            const scalar_t o = Of[s * 3 + d];
            scalar_t* pd = p0 + d * C;
            for (int64_t c = 0; c < C; ++c) pd[c] += gs[c] * o;
          }
        }
      }
    });
    // Second pass: each (d, c) sums the chunks' partials in chunk order.
    scalar_t* GW = grad_weight.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, 3 * C, 64, [&](int64_t begin, int64_t end) {
      for (int64_t chunk = 0; chunk < chunks; ++chunk) {
        for (int64_t e = begin; e < end; ++e) GW[e] += P[chunk * 3 * C + e];
      }
    });
  });
  return {grad_g, grad_offset, grad_weight.t().contiguous()};
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) {
  m.impl("edge_relu_mean", &edge_relu_mean_cpu);
  m.impl("edge_relu_mean_backward", &edge_relu_mean_backward_cpu);
  m.impl("gather_max", &gather_max_cpu);
  m.impl("gather_max_backward", &gather_max_backward_cpu);
  m.impl("neighbour_max", &neighbour_max_cpu);
  m.impl("gather_offset_linear", &gather_offset_linear_cpu);
  m.impl("gather_offset_linear_backward", &gather_offset_linear_backward_cpu);
}

}  // namespace msecnet

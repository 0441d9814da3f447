// CPU kernels of the weighted gather out[i] = sum_j weight[i, j] * feat[idx[i, j]] (3-NN
// interpolation) and its deterministic backward pass. Threads split output rows; inner loops run
// along contiguous channels.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "gather_common.h"

namespace msecnet {
namespace {

constexpr int64_t kRowGrain = 8;

at::Tensor interpolate_cpu(const at::Tensor& feat, const at::Tensor& idx, const at::Tensor& weight) {
  check_interpolate(feat, idx, weight);
  const int64_t m = idx.size(0), k = idx.size(1), C = feat.size(1);
  at::Tensor out = at::zeros({m, C}, feat.options());
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "interpolate_cpu", [&] {
    const scalar_t* F = feat.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    const scalar_t* W = weight.const_data_ptr<scalar_t>();
    scalar_t* O = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, m, kRowGrain, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        scalar_t* o = O + i * C;
        for (int64_t j = 0; j < k; ++j) {
          const int64_t r = I[i * k + j];
          if (r < 0) continue;
          const scalar_t w = W[i * k + j];
          const scalar_t* fr = F + r * C;
          for (int64_t c = 0; c < C; ++c) o[c] += w * fr[c];
        }
      }
    });
  });
  return out;
}

// grad_feat[r] = sum over slots s = (i, j) with idx[s] = r of weight[s] * grad_out[i] (through the
// inverse map, fixed order); grad_weight[s] = <grad_out[i], feat[idx[s]]>, 0 on empty slots.
std::tuple<at::Tensor, at::Tensor> interpolate_backward_cpu(const at::Tensor& grad_out, const at::Tensor& feat,
                                                            const at::Tensor& idx, const at::Tensor& weight) {
  check_interpolate(feat, idx, weight);
  check_grad(grad_out, {idx.size(0), feat.size(1)}, feat);
  const int64_t n = feat.size(0), m = idx.size(0), k = idx.size(1), C = feat.size(1);
  at::Tensor grad_feat = at::zeros_like(feat);
  at::Tensor grad_weight = at::zeros_like(weight);
  const InverseMap inv = inverse_map(idx, n);
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "interpolate_backward_cpu", [&] {
    const scalar_t* G = grad_out.const_data_ptr<scalar_t>();
    const scalar_t* F = feat.const_data_ptr<scalar_t>();
    const int64_t* I = idx.const_data_ptr<int64_t>();
    const scalar_t* W = weight.const_data_ptr<scalar_t>();
    const int64_t* order = inv.order.const_data_ptr<int64_t>();
    const int64_t* ptr = inv.row_ptr.const_data_ptr<int64_t>();
    scalar_t* GF = grad_feat.mutable_data_ptr<scalar_t>();
    scalar_t* GW = grad_weight.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, n, kRowGrain, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        scalar_t* acc = GF + r * C;
        for (int64_t p = ptr[r]; p < ptr[r + 1]; ++p) {
          const int64_t s = order[p];
          const scalar_t w = W[s];
          const scalar_t* gi = G + (s / k) * C;
          for (int64_t c = 0; c < C; ++c) acc[c] += w * gi[c];
        }
      }
    });
    at::parallel_for(0, m, kRowGrain, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        const scalar_t* gi = G + i * C;
        for (int64_t j = 0; j < k; ++j) {
          const int64_t r = I[i * k + j];
          if (r < 0) continue;
          const scalar_t* fr = F + r * C;
          scalar_t dot = 0;
          for (int64_t c = 0; c < C; ++c) dot += gi[c] * fr[c];
          GW[i * k + j] = dot;
        }
      }
    });
  });
  return {grad_feat, grad_weight};
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) {
  m.impl("interpolate", &interpolate_cpu);
  m.impl("interpolate_backward", &interpolate_backward_cpu);
}

}  // namespace msecnet

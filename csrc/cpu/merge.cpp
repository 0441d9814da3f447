// The fold of the full-cloud merge on the CPU: every point folds its entries in entry order (the
// inverse map lists them so), points in parallel; the definition is the wave loop in merge.py.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "gather_common.h"
#include "merge_common.h"

namespace msecnet {
namespace {

at::Tensor merge_fold_cpu(const at::Tensor& pred, const at::Tensor& rows, const at::Tensor& vectors, double decay,
                          double gain) {
  check_merge_fold(pred, rows, vectors);
  const int64_t n = pred.size(0);
  check_index_range(rows, n, "rows", /*allow_none=*/false);  // every entry is a point of the cloud
  at::Tensor out = pred.clone();
  if (rows.numel() == 0) return out;
  const InverseMap inv = inverse_map(rows, n);
  const int64_t* order = inv.order.const_data_ptr<int64_t>();
  const int64_t* ptr = inv.row_ptr.const_data_ptr<int64_t>();
  const float* V = vectors.const_data_ptr<float>();
  float* O = out.mutable_data_ptr<float>();
  const float d = static_cast<float>(decay), g = static_cast<float>(gain);
  at::parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
    for (int64_t r = begin; r < end; ++r)
      for (int64_t p = ptr[r]; p < ptr[r + 1]; ++p) fold_step(O + r * 3, V + order[p] * 3, d, g);
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) { m.impl("merge_fold", &merge_fold_cpu); }

}  // namespace msecnet

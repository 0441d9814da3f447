// The host step of the batched patch cover (msecnet/inference/cover.py, `patch_cover`): replay the
// reference's centre choices on one pass's candidates. The steps are sequential (each pick changes
// the potentials the next one compares), a few hundred per cloud over a few hundred candidates; in
// numpy each step costs microseconds of interpreter while the GPU waits for the pass to finish.
#include <ATen/ATen.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "common.h"

namespace msecnet {
namespace {

at::Tensor cover_replay_cpu(const at::Tensor& potential, const at::Tensor& rows, const at::Tensor& bound,
                            const at::Tensor& among) {
  for (const at::Tensor* t : {&potential, &rows, &bound, &among}) {
    MSECNET_CHECK(t->device().is_cpu(), "cover_replay runs on the host: pass CPU tensors");
    MSECNET_CHECK(t->scalar_type() == at::kLong, "cover_replay takes int64 tensors, got ", t->scalar_type());
  }
  const int64_t m = potential.numel();
  MSECNET_CHECK(potential.dim() == 1 && rows.dim() == 1 && rows.numel() == m, "potential and rows must be (m,)");
  MSECNET_CHECK(among.dim() == 2 && among.size(0) == m && among.size(1) == m, "among must be (m, m)");
  MSECNET_CHECK(bound.numel() == 2, "bound must be (potential, row) of the first non-candidate, or (-1, -1)");
  const at::Tensor a = among.contiguous(), r = rows.contiguous(), b = bound.contiguous();
  const int64_t* A = a.const_data_ptr<int64_t>();
  const int64_t* R = r.const_data_ptr<int64_t>();
  const int64_t bound_potential = b.const_data_ptr<int64_t>()[0], bound_row = b.const_data_ptr<int64_t>()[1];
  const at::Tensor p0 = potential.contiguous();
  std::vector<int64_t> p(p0.const_data_ptr<int64_t>(), p0.const_data_ptr<int64_t>() + m);
  std::vector<int64_t> picks;
  while (static_cast<int64_t>(picks.size()) < m) {  // bounds the loop when there is no bound
    int64_t j = 0;  // the smallest (potential, row)
    for (int64_t s = 1; s < m; ++s)
      if (p[s] < p[j] || (p[s] == p[j] && R[s] < R[j])) j = s;
    if (bound_row >= 0 && (p[j] > bound_potential || (p[j] == bound_potential && R[j] > bound_row))) break;
    picks.push_back(j);
    const int64_t* added = A + j * m;
    for (int64_t s = 0; s < m; ++s) p[s] += added[s];
  }
  at::Tensor out = at::empty({static_cast<int64_t>(picks.size())}, potential.options());
  std::copy(picks.begin(), picks.end(), out.mutable_data_ptr<int64_t>());
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) { m.impl("cover_replay", &cover_replay_cpu); }

}  // namespace msecnet

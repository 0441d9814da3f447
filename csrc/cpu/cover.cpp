// The replay step of the batched patch cover on the CPU (msecnet/inference/cover.py, `patch_cover`):
// replay the reference's centre choices on one pass's candidates. The steps are sequential (each
// pick changes the potentials the next one compares), a few hundred per cloud over a few hundred
// candidates; in numpy each step costs microseconds of interpreter.
#include <torch/library.h>

#include <vector>

#include "cover_common.h"

namespace msecnet {
namespace {

std::tuple<at::Tensor, at::Tensor> cover_replay_cpu(const at::Tensor& potential, const at::Tensor& rows,
                                                    const at::Tensor& bound, const at::Tensor& among) {
  check_cover_replay(potential, rows, bound, among);
  const int64_t m = potential.numel(), stride = m ? among.stride(0) : 0;
  const int64_t* A = among.const_data_ptr<int64_t>();
  const int64_t* R = rows.const_data_ptr<int64_t>();
  const int64_t bound_potential = bound.const_data_ptr<int64_t>()[0], bound_row = bound.const_data_ptr<int64_t>()[1];
  std::vector<int64_t> p(potential.const_data_ptr<int64_t>(), potential.const_data_ptr<int64_t>() + m);
  at::Tensor picks = at::full({m}, -1, potential.options());
  int64_t* P = picks.mutable_data_ptr<int64_t>();
  int64_t count = 0;
  for (; count < m; ++count) {  // at most m picks: bounds the loop when there is no bound
    int64_t j = 0;  // the smallest (potential, row)
    for (int64_t s = 1; s < m; ++s)
      if (p[s] < p[j] || (p[s] == p[j] && R[s] < R[j])) j = s;
    if (bound_row >= 0 && (p[j] > bound_potential || (p[j] == bound_potential && R[j] > bound_row))) break;
    P[count] = j;
    const int64_t* added = A + j * stride;
    for (int64_t s = 0; s < m; ++s) p[s] += added[s];
  }
  return {picks, at::full({1}, count, potential.options())};
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) { m.impl("cover_replay", &cover_replay_cpu); }

}  // namespace msecnet

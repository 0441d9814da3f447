// One pass of the batched patch cover on the CPU (msecnet/inference/cover.py, `cover_passes`): the
// candidates' table, the replay of the reference's centre choices on them, and the commit of the
// picks. The replay's steps are sequential (each pick changes the potentials the next one compares),
// a few hundred per cloud over a few hundred candidates; in numpy each step costs microseconds of
// interpreter, and the table and commit are a dozen tensor ops each in Python.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "cover_common.h"
#include "gather_common.h"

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

std::tuple<at::Tensor, at::Tensor> cover_table_cpu(const at::Tensor& idx, const at::Tensor& dist2,
                                                   const at::Tensor& rows, int64_t num_points, int64_t inner) {
  check_cover_table(idx, dist2, rows, num_points, inner);
  check_index_range(idx, num_points, "idx", false);
  check_index_range(rows.view({-1, 1}), num_points, "rows", false);
  const int64_t m = idx.size(0), k = idx.size(1);
  at::Tensor increments = at::empty({m, inner}, idx.options());
  at::Tensor among = at::zeros({m, m}, idx.options());
  std::vector<int64_t> slot(num_points, -1);  // a row's place among the candidates
  const int64_t* R = rows.const_data_ptr<int64_t>();
  for (int64_t j = 0; j < m; ++j) slot[R[j]] = j;
  const int64_t* I = idx.const_data_ptr<int64_t>();
  int64_t* inc = increments.mutable_data_ptr<int64_t>();
  int64_t* A = among.mutable_data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(dist2.scalar_type(), "cover_table", [&] {
    const scalar_t* D = dist2.const_data_ptr<scalar_t>();
    at::parallel_for(0, m, 16, [&](int64_t begin, int64_t end) {
      for (int64_t s = begin; s < end; ++s) {
        const double d2_max = static_cast<double>(D[s * k + inner - 1]);
        for (int64_t t = 0; t < inner; ++t) {
          const int64_t value = potential_increment(static_cast<double>(D[s * k + t]), d2_max);
          inc[s * inner + t] = value;
          const int64_t j = slot[I[s * k + t]];
          if (j >= 0) A[s * m + j] = value;
        }
      }
    });
  });
  return {increments, among};
}

at::Tensor cover_commit_cpu(const at::Tensor& picks, const at::Tensor& count, const at::Tensor& idx,
                            const at::Tensor& increments, at::Tensor covered, at::Tensor potential) {
  check_cover_commit(picks, count, idx, increments, covered, potential);
  const int64_t n = covered.numel(), m = idx.size(0), k = idx.size(1), inner = increments.size(1);
  check_index_range(idx, n, "idx", false);
  const int64_t* P = picks.const_data_ptr<int64_t>();
  const int64_t picked = std::clamp<int64_t>(count.const_data_ptr<int64_t>()[0], 0, m);
  for (int64_t r = 0; r < picked; ++r)
    MSECNET_CHECK(P[r] >= 0 && P[r] < m, "cover_commit's picks[", r, "] = ", P[r], " is not a slot in [0, ", m, ")");
  const int64_t* I = idx.const_data_ptr<int64_t>();
  // The first pick whose patch holds each point; the cover is complete at the latest of them over
  // the points not covered before the pass (never: some point stays outside every pick's patch).
  constexpr int64_t kNever = INT64_MAX;
  std::vector<int64_t> first(n, kNever);
  for (int64_t r = picked - 1; r >= 0; --r)
    for (int64_t c = 0; c < k; ++c) first[I[P[r] * k + c]] = r;
  bool* cov = covered.mutable_data_ptr<bool>();
  int64_t last_needed = -1;
  for (int64_t p = 0; p < n; ++p)
    if (!cov[p]) last_needed = std::max(last_needed, first[p]);
  const bool done = last_needed < picked;
  const int64_t taken = done ? last_needed + 1 : picked;
  const int64_t* inc = increments.const_data_ptr<int64_t>();
  int64_t* pot = potential.mutable_data_ptr<int64_t>();
  for (int64_t r = 0; r < taken; ++r) {
    const int64_t* patch = I + P[r] * k;
    for (int64_t c = 0; c < k; ++c) cov[patch[c]] = true;
    for (int64_t c = 0; c < inner; ++c) pot[patch[c]] += inc[P[r] * inner + c];
  }
  at::Tensor out = at::empty({2}, idx.options());
  out.mutable_data_ptr<int64_t>()[0] = taken;
  out.mutable_data_ptr<int64_t>()[1] = done;
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) {
  m.impl("cover_table", &cover_table_cpu);
  m.impl("cover_replay", &cover_replay_cpu);
  m.impl("cover_commit", &cover_commit_cpu);
}

}  // namespace msecnet

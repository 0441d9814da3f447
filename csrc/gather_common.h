// Host-side helpers of the feature gathers (interpolate, edge_relu_mean, gather_max,
// gather_offset_linear) shared by their CPU and CUDA launchers: argument checks and the inverse
// (CSR) map that makes the backward passes deterministic.
#pragma once
#include <ATen/ATen.h>

#include <cstdint>
#include <limits>

#include "common.h"

namespace msecnet {

// Feature dtypes: CPU float32/float64, CUDA additionally float16/bfloat16.
inline void check_feature_dtype(const at::Tensor& t, const char* name) {
  const auto dt = t.scalar_type();
  const bool ok = dt == at::kFloat || dt == at::kDouble ||
                  (t.is_cuda() && (dt == at::kHalf || dt == at::kBFloat16));
  MSECNET_CHECK(ok, name, " has dtype ", dt, "; use float32 or float64",
                t.is_cuda() ? " (or float16/bfloat16)" : " on the CPU (float16/bfloat16 run on CUDA)");
}

// A contiguous (rows, C) feature tensor of such a dtype.
inline void check_features(const at::Tensor& t, const char* name) {
  MSECNET_CHECK(t.dim() == 2, name, " must have shape (n, C), got ", t.sizes());
  MSECNET_CHECK(t.is_contiguous(), name, " must be contiguous");
  check_feature_dtype(t, name);
}

inline void check_like(const at::Tensor& t, const char* name, const at::Tensor& like, const char* like_name) {
  MSECNET_CHECK(t.device() == like.device(), name, " is on ", t.device(), " but ", like_name, " is on ",
                like.device(), "; move them to one device");
  MSECNET_CHECK(t.scalar_type() == like.scalar_type(), name, " has dtype ", t.scalar_type(), " but ",
                like_name, " has ", like.scalar_type(), "; cast one of them");
  MSECNET_CHECK(t.is_contiguous(), name, " must be contiguous");
}

// Every entry of idx must be -1 (no neighbour) or a row in [0, num_rows). Checked here on the CPU;
// CUDA kernels check it with a device-side assert, as a host-side check would need a sync.
// Entries must be rows 0..num_rows-1, or -1 (no row) where allow_none.
inline void check_index_range(const at::Tensor& idx, int64_t num_rows, const char* name = "idx",
                              bool allow_none = true) {
  if (!idx.is_cpu() || idx.numel() == 0) return;
  auto [lo, hi] = at::aminmax(idx);
  const int64_t lo_v = lo.item<int64_t>(), hi_v = hi.item<int64_t>();
  if (lo_v >= (allow_none ? -1 : 0) && hi_v < num_rows) return;
  MSECNET_CHECK(num_rows > 0, name, " holds indices in [", lo_v, ", ", hi_v, "] but there are no rows to index",
                allow_none ? ", so every entry must be -1 (none)" : "");
  MSECNET_CHECK(false, name, " holds indices in [", lo_v, ", ", hi_v, "] but valid entries are ",
                allow_none ? "-1 (none) or " : "", "rows 0..", num_rows - 1);
}

struct InverseMap {
  at::Tensor order;    // (num_keys,) int64: slot numbers grouped by key, ascending within a key
  at::Tensor row_ptr;  // (num_buckets + 1,) int64: slots of key r are order[row_ptr[r] : row_ptr[r + 1]]
};

// A forward gather reads row keys[s] for every slot s; its backward has to add a value per slot into
// row keys[s]. Floating-point atomics would make the result change from run to run, so instead the
// backward passes visit, for every output row r, the slots pointing at r in ascending slot order and
// sum them in registers. The map is built with ATen ops on the keys' device: a stable sort (slots of
// one key keep ascending order) and row pointers by binary search. Negative keys (-1 = no neighbour)
// are parked past the last bucket and never visited. The sort takes 32-bit keys where the rows fit:
// a radix sort's passes scale with the key width (on the CPU too: half the time of 64-bit keys).
inline InverseMap inverse_map(const at::Tensor& keys, int64_t num_buckets) {
  const at::Tensor flat = keys.reshape(-1);
  const bool narrow = num_buckets < std::numeric_limits<int32_t>::max();
  const at::Tensor key = narrow ? flat.to(at::kInt) : flat;
  const at::Tensor parked = at::where(key < 0, at::full({}, num_buckets, key.options()), key);
  auto [sorted, order] = at::sort(parked, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  at::Tensor row_ptr = at::searchsorted(sorted, at::arange(num_buckets + 1, key.options()));
  return {order.contiguous(), row_ptr.contiguous()};  // searchsorted gives int64 positions
}

// Number of valid (>= 0) entries of each idx row, at least 1: the divisor of a neighbour mean.
inline at::Tensor valid_counts(const at::Tensor& idx) {
  return at::clamp_min((idx >= 0).sum(1), 1).contiguous();
}

// ---- argument checks of each op, shared by the CPU and CUDA launchers ----
inline void check_interpolate(const at::Tensor& feat, const at::Tensor& idx, const at::Tensor& weight) {
  check_features(feat, "feat");
  check_index(idx, feat);
  MSECNET_CHECK(weight.sizes() == idx.sizes(), "weight must have the shape of idx ", idx.sizes(), ", got ",
                weight.sizes());
  check_like(weight, "weight", feat, "feat");
  check_index_range(idx, feat.size(0));
}

inline void check_grad(const at::Tensor& grad_out, at::IntArrayRef shape, const at::Tensor& like) {
  MSECNET_CHECK(grad_out.sizes() == shape, "grad_out must have shape ", shape, ", got ", grad_out.sizes());
  check_like(grad_out, "grad_out", like, "the forward input");
}

inline void check_neighbourhoods(const at::Tensor& u, const at::Tensor& idx) {
  check_features(u, "u");
  check_index(idx, u);
  MSECNET_CHECK(idx.size(0) == u.size(0), "idx has ", idx.size(0), " rows but u has ", u.size(0),
                ": edge_relu_mean takes one neighbourhood per row of u");
  check_index_range(idx, u.size(0));
}

// edge_relu_mean's per-channel counts of larger neighbours, kept for its backward (so the backward
// need not gather the forward's neighbours again): uint8, (0, C) when not asked for. Uninitialised:
// the forward kernels write every row, as they write out.
inline at::Tensor larger_counts(const at::Tensor& u, const at::Tensor& idx, bool count_larger) {
  MSECNET_CHECK(!count_larger || idx.size(1) <= 255, "edge_relu_mean counts larger neighbours in uint8 for its "
                "backward, so count_larger needs k <= 255, got k = ", idx.size(1));
  return at::empty({count_larger ? u.size(0) : 0, u.size(1)}, u.options().dtype(at::kByte));
}

inline void check_larger(const at::Tensor& larger, const at::Tensor& u) {
  MSECNET_CHECK(larger.scalar_type() == at::kByte && larger.sizes() == u.sizes() && larger.device() == u.device() &&
                    larger.is_contiguous(),
                "larger must be the uint8 counts that edge_relu_mean(u, idx, count_larger=True) returned (shape ",
                u.sizes(), "), got ", larger.scalar_type(), " ", larger.sizes(),
                "; differentiate through msecnet.ops.edge_relu_mean, which keeps them");
}

inline void check_gather_max_backward(const at::Tensor& grad_out, const at::Tensor& argmax, const at::Tensor& idx,
                                      int64_t num_rows) {
  check_features(grad_out, "grad_out");
  check_index(idx, grad_out);
  MSECNET_CHECK(idx.size(0) == grad_out.size(0), "idx must have one neighbourhood per row of grad_out (",
                grad_out.size(0), "), got ", idx.size(0));
  MSECNET_CHECK(argmax.scalar_type() == at::kLong && argmax.sizes() == grad_out.sizes(),
                "argmax must be an int64 tensor of the shape of grad_out ", grad_out.sizes(), ", got ",
                argmax.scalar_type(), " ", argmax.sizes());
  MSECNET_CHECK(argmax.device() == grad_out.device(), "argmax is on ", argmax.device(), " but grad_out is on ",
                grad_out.device());
  MSECNET_CHECK(argmax.is_contiguous(), "argmax must be contiguous");
  MSECNET_CHECK(num_rows >= 0, "num_rows must be non-negative, got ", num_rows);
  check_index_range(argmax, num_rows, "argmax");
}

inline void check_neighbour_max(const at::Tensor& x) {
  MSECNET_CHECK(x.dim() == 3, "x must have shape (m, k, C), got ", x.sizes());
  MSECNET_CHECK(x.size(1) >= 1, "neighbour_max takes the max over k >= 1 slots per row, got k = 0");
  MSECNET_CHECK(x.is_contiguous(), "x must be contiguous");
  check_feature_dtype(x, "x");
}

// offset and weight of gather_offset_linear(_backward), checked against `like` (g, or grad_out).
inline void check_offset_linear(const at::Tensor& idx, const at::Tensor& offset, const at::Tensor& weight,
                                int64_t channels, const at::Tensor& like, const char* like_name) {
  check_index(idx, like);
  MSECNET_CHECK(offset.dim() == 3 && offset.size(0) == idx.size(0) && offset.size(1) == idx.size(1) &&
                    offset.size(2) == 3,
                "offset must have shape (m, k, 3) = (", idx.size(0), ", ", idx.size(1), ", 3), got ", offset.sizes());
  MSECNET_CHECK(weight.dim() == 2 && weight.size(0) == channels && weight.size(1) == 3,
                "weight must have shape (C, 3) = (", channels, ", 3), got ", weight.sizes());
  check_like(offset, "offset", like, like_name);
  check_like(weight, "weight", like, like_name);
}

inline void check_offset_linear_backward(const at::Tensor& grad_out, const at::Tensor& idx, const at::Tensor& offset,
                                         const at::Tensor& weight, int64_t num_rows) {
  MSECNET_CHECK(num_rows >= 0, "num_rows must be non-negative, got ", num_rows);
  MSECNET_CHECK(grad_out.dim() == 3, "grad_out must have shape (m, k, C), got ", grad_out.sizes());
  check_feature_dtype(grad_out, "grad_out");
  check_offset_linear(idx, offset, weight, grad_out.size(2), grad_out, "grad_out");
  check_grad(grad_out, {idx.size(0), idx.size(1), weight.size(0)}, offset);
}

}  // namespace msecnet

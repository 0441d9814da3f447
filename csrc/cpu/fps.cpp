// Farthest point sampling on the CPU (float32 / float64), segments in parallel.
//
// Two paths with one result (the reference's indices, ties to the lowest index):
//  - scan: small segments copied into padded SoA arrays; one vectorised pass per round updates the
//    running minimum and finds the argmax (GCC/Clang vector extensions, an AVX2 clone on x86).
//  - bucket tree: large segments split into a kd-tree of buckets with bounding boxes; each node keeps
//    the largest running distance below it. A round descends only into nodes whose box can be
//    closer to the new sample than that largest distance, so late rounds touch a few buckets.
//    The box bound is computed with the same rounded operations as the point distances, and
//    rounding is monotonic, so a skipped point's distance could not have changed: results are exact.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <limits>
#include <numeric>
#include <vector>

#include "common.h"

// CUDA uses __fmul_rn/__fadd_rn; here no expression may be contracted into an FMA either.
#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__)) && !defined(__clang__)
#define MSECNET_SIMD_CLONES __attribute__((target_clones("avx2", "default")))
#else
#define MSECNET_SIMD_CLONES
#endif

namespace msecnet {
namespace {

// Segments with at least this many points, sampled at least kBucketMinSamples times, use the
// bucket tree (the scan wins below: measured with benchmarks/bench_ops.py).
constexpr int64_t kBucketMinPoints = 4096;
constexpr int64_t kBucketMinSamples = 64;
constexpr int64_t kLeafSize = 32;

template <typename T>
inline bool better(T d1, int64_t i1, T d2, int64_t i2) {
  return d1 > d2 || (d1 == d2 && i1 < i2);
}

// ---------------------------------------------------------------- scan path
template <typename T> struct Simd;
template <> struct Simd<float> {
  typedef float vec __attribute__((vector_size(32)));
  typedef int32_t ivec __attribute__((vector_size(32)));
};
template <> struct Simd<double> {
  typedef double vec __attribute__((vector_size(32)));
  typedef int64_t ivec __attribute__((vector_size(32)));
};

// dist = min(dist, |p - c|^2) over n points (n a multiple of the lane count, padding rows hold
// dist = -inf so they never win); returns the argmax, lowest index on ties.
template <typename T>
inline __attribute__((always_inline)) int64_t scan_round_impl(const T* x, const T* y, const T* z, T* dist,
                                                              int64_t n, T cx, T cy, T cz) {
  using vec = typename Simd<T>::vec;
  using ivec = typename Simd<T>::ivec;
  constexpr int L = sizeof(vec) / sizeof(T);
  vec best_d;
  ivec best_i, lane_i;
  for (int j = 0; j < L; ++j) {
    best_d[j] = -std::numeric_limits<T>::infinity();
    best_i[j] = 0;
    lane_i[j] = j;
  }
  const vec zero = {};
  const vec vcx = zero + cx, vcy = zero + cy, vcz = zero + cz;
  for (int64_t i = 0; i < n; i += L) {
    vec dx, dy, dz, d;
    __builtin_memcpy(&dx, x + i, sizeof(vec));
    __builtin_memcpy(&dy, y + i, sizeof(vec));
    __builtin_memcpy(&dz, z + i, sizeof(vec));
    __builtin_memcpy(&d, dist + i, sizeof(vec));
    dx -= vcx;
    dy -= vcy;
    dz -= vcz;
    const vec s = dx * dx + dy * dy + dz * dz;
    d = s < d ? s : d;
    __builtin_memcpy(dist + i, &d, sizeof(vec));
    const ivec gt = d > best_d;  // strict: the earlier (lower) index of a lane keeps ties
    best_d = gt ? d : best_d;
    best_i = gt ? lane_i : best_i;
    lane_i += L;
  }
  T bd = best_d[0];
  int64_t bi = best_i[0];
  for (int j = 1; j < L; ++j)
    if (better<T>(best_d[j], best_i[j], bd, bi)) bd = best_d[j], bi = best_i[j];
  return bi;
}

MSECNET_SIMD_CLONES int64_t scan_round(const float* x, const float* y, const float* z, float* d, int64_t n,
                                       float cx, float cy, float cz) {
  return scan_round_impl<float>(x, y, z, d, n, cx, cy, cz);
}
MSECNET_SIMD_CLONES int64_t scan_round(const double* x, const double* y, const double* z, double* d, int64_t n,
                                       double cx, double cy, double cz) {
  return scan_round_impl<double>(x, y, z, d, n, cx, cy, cz);
}

template <typename T>
void fps_scan(const T* pts, int64_t n, int64_t count, int64_t start, int64_t* out) {
  constexpr int64_t L = 32 / sizeof(T);
  const int64_t padded = (n + L - 1) / L * L;
  std::vector<T> buf(4 * padded);
  T *x = buf.data(), *y = x + padded, *z = y + padded, *dist = z + padded;
  for (int64_t i = 0; i < padded; ++i) {
    const T* p = pts + 3 * std::min(i, n - 1);
    x[i] = p[0], y[i] = p[1], z[i] = p[2];
    dist[i] = i < n ? std::numeric_limits<T>::infinity() : -std::numeric_limits<T>::infinity();
  }
  int64_t cur = start;
  for (int64_t r = 0; r < count; ++r) {
    out[r] = cur;
    if (r + 1 < count) cur = scan_round(x, y, z, dist, padded, x[cur], y[cur], z[cur]);
  }
}

// ---------------------------------------------------------------- bucket-tree path
template <typename T>
class BucketTree {
 public:
  BucketTree(const T* pts, int64_t n) : rows_(n), dist_(n, std::numeric_limits<T>::infinity()) {
    for (int64_t i = 0; i < n; ++i) rows_[i] = Row{{pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]}, static_cast<int32_t>(i)};
    nodes_.reserve(4 * (n / kLeafSize + 1));
    build(0, n);
  }

  // Lowers the running distances by the new sample (cx, cy, cz); returns the next sample.
  int64_t round(T cx, T cy, T cz) {
    update(0, cx, cy, cz);
    return nodes_[0].best_id;
  }

 private:
  struct Row {
    T p[3];
    int32_t id;  // local input index
  };
  struct Node {
    T lo[3], hi[3];
    T best_d;         // largest running distance below this node
    int32_t best_id;  // its point (local input index), lowest on ties
    int32_t begin, end, left, right;  // left < 0: leaf holding rows [begin, end)
  };

  // Split at the middle of the widest axis, until kLeafSize rows (or identical points) remain.
  int32_t build(int64_t begin, int64_t end) {
    const int32_t id = static_cast<int32_t>(nodes_.size());
    nodes_.push_back(Node{});
    Node nd{};
    for (int a = 0; a < 3; ++a) nd.lo[a] = std::numeric_limits<T>::infinity(), nd.hi[a] = -nd.lo[a];
    int32_t lowest = std::numeric_limits<int32_t>::max();
    for (int64_t i = begin; i < end; ++i) {
      const Row& r = rows_[i];
      for (int a = 0; a < 3; ++a) nd.lo[a] = std::min(nd.lo[a], r.p[a]), nd.hi[a] = std::max(nd.hi[a], r.p[a]);
      lowest = std::min(lowest, r.id);
    }
    nd.best_d = std::numeric_limits<T>::infinity();
    nd.best_id = lowest;
    nd.begin = static_cast<int32_t>(begin), nd.end = static_cast<int32_t>(end);
    nd.left = nd.right = -1;
    int axis = 0;
    for (int a = 1; a < 3; ++a)
      if (nd.hi[a] - nd.lo[a] > nd.hi[axis] - nd.lo[axis]) axis = a;
    const T split = nd.lo[axis] + (nd.hi[axis] - nd.lo[axis]) / 2;
    if (end - begin > kLeafSize && split > nd.lo[axis]) {  // else identical (or adjacent) values
      const int64_t mid = std::partition(rows_.begin() + begin, rows_.begin() + end,
                                         [=](const Row& r) { return r.p[axis] < split; }) - rows_.begin();
      nd.left = build(begin, mid);
      nd.right = build(mid, end);
    }
    nodes_[id] = nd;
    return id;
  }

  // Squared distance from c to the box, with the operations of the point distance (see top).
  static T box_bound(const Node& nd, T cx, T cy, T cz) {
    const T gx = std::max({nd.lo[0] - cx, cx - nd.hi[0], T(0)});
    const T gy = std::max({nd.lo[1] - cy, cy - nd.hi[1], T(0)});
    const T gz = std::max({nd.lo[2] - cz, cz - nd.hi[2], T(0)});
    return sq_dist_cpu<T>(gx, gy, gz);
  }

  void update(int32_t id, T cx, T cy, T cz) {
    Node& nd = nodes_[id];
    if (!(box_bound(nd, cx, cy, cz) < nd.best_d)) return;  // no distance below can shrink
    if (nd.left < 0) {
      T bd = -1;
      int32_t bi = 0;
      for (int32_t i = nd.begin; i < nd.end; ++i) {
        const Row& r = rows_[i];
        const T d = std::min(dist_[i], sq_dist_cpu<T>(r.p[0] - cx, r.p[1] - cy, r.p[2] - cz));
        dist_[i] = d;
        if (better<T>(d, r.id, bd, bi)) bd = d, bi = r.id;
      }
      nd.best_d = bd, nd.best_id = bi;
      return;
    }
    update(nd.left, cx, cy, cz);
    update(nd.right, cx, cy, cz);
    const Node &l = nodes_[nd.left], &r = nodes_[nd.right];
    const bool left_wins = better<T>(l.best_d, l.best_id, r.best_d, r.best_id);
    nd.best_d = left_wins ? l.best_d : r.best_d;
    nd.best_id = left_wins ? l.best_id : r.best_id;
  }

  std::vector<Row> rows_;  // in bucket order
  std::vector<T> dist_;    // running distance of each row
  std::vector<Node> nodes_;
};

template <typename T>
void fps_buckets(const T* pts, int64_t count, int64_t start, BucketTree<T>& tree, int64_t* out) {
  int64_t cur = start;
  for (int64_t r = 0; r < count; ++r) {
    out[r] = cur;
    if (r + 1 < count) cur = tree.round(pts[3 * cur], pts[3 * cur + 1], pts[3 * cur + 2]);
  }
}

template <typename T>
void fps_segment(const T* pts, int64_t n, int64_t count, int64_t start, int64_t* out) {
  if (count == 0) return;
  if (n >= kBucketMinPoints && count >= kBucketMinSamples) {
    BucketTree<T> tree(pts, n);
    fps_buckets(pts, count, start, tree, out);
  } else {
    fps_scan(pts, n, count, start, out);
  }
}

at::Tensor fps_cpu(const at::Tensor& points, const at::Tensor& offsets, const at::Tensor& sample_offsets,
                   int64_t total_samples, int64_t start) {
  check_points(points, "points");
  check_offsets(offsets, "offsets", points);
  check_offsets(sample_offsets, "sample_offsets", points);
  MSECNET_CHECK(points.scalar_type() == at::kFloat || points.scalar_type() == at::kDouble,
                "fps on the CPU takes float32 or float64 points, got ", points.scalar_type());
  check_finite_points(points, "points");
  MSECNET_CHECK(offsets.numel() == sample_offsets.numel(), "offsets has ", offsets.numel(),
                " segments but sample_offsets has ", sample_offsets.numel());
  MSECNET_CHECK(start >= 0, "start must be a non-negative local index, got ", start);
  const int64_t num_segments = offsets.numel();
  const int32_t* off = offsets.data_ptr<int32_t>();
  const int32_t* soff = sample_offsets.data_ptr<int32_t>();
  for (int64_t s = 0; s < num_segments; ++s) {
    const int64_t size = off[s] - segment_begin(off, s), count = soff[s] - segment_begin(soff, s);
    MSECNET_CHECK(size >= 0 && count >= 0, "offsets and sample_offsets must be non-decreasing cumulative ends");
    MSECNET_CHECK(count <= size, "segment ", s, " has ", size, " points but ", count, " samples were asked for");
    MSECNET_CHECK(count == 0 || start < size, "start=", start, " is outside segment ", s, " (", size, " points)");
  }
  MSECNET_CHECK(num_segments == 0 || off[num_segments - 1] == points.size(0), "offsets[-1] = ",
                num_segments ? off[num_segments - 1] : 0, " must equal the number of points (", points.size(0), ")");
  const int64_t expected = num_segments ? soff[num_segments - 1] : 0;
  MSECNET_CHECK(total_samples == expected, "total_samples = ", total_samples, " but sample_offsets[-1] = ", expected);

  at::Tensor out = at::empty({total_samples}, offsets.options().dtype(at::kLong));
  int64_t* o = out.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(points.scalar_type(), "msecnet_fps_cpu", [&] {
    const scalar_t* p = points.data_ptr<scalar_t>();
    at::parallel_for(0, num_segments, 1, [&](int64_t s0, int64_t s1) {
      for (int64_t s = s0; s < s1; ++s) {
        const int64_t begin = segment_begin(off, s), sbegin = segment_begin(soff, s);
        int64_t* seg_out = o + sbegin;
        fps_segment<scalar_t>(p + 3 * begin, off[s] - begin, soff[s] - sbegin, start, seg_out);
        for (int64_t r = 0; r < soff[s] - sbegin; ++r) seg_out[r] += begin;
      }
    });
  });
  return out;
}

}  // namespace
}  // namespace msecnet

TORCH_LIBRARY_IMPL(msecnet, CPU, m) { m.impl("fps", &msecnet::fps_cpu); }

// k nearest neighbours on the CPU (msecnet::knn; semantics in msecnet/ops/neighbors.py).
//
// Segments with few ref points are searched by brute force; large ones through a uniform grid
// (csrc/cpu/knn_grid.h) built per call with a counting sort. Both feed the same selector, ordered
// by (squared distance, index), so the paths agree exactly and ties go to the lowest index. For
// small k the grid path scans each occupied cell's 3 x 3 x 3 block once for all of its queries.
// Queries run in parallel (at::parallel_for); memory is the output plus O(n) for the grid.
// Distances are dx*dx + dy*dy + dz*dz in the input dtype, left to right: setup.py builds for the
// x86-64 baseline, which has no FMA to contract them into, so the bits match the reference.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <limits>
#include <vector>

#include "common.h"
#include "cpu/knn_grid.h"

namespace msecnet {
namespace {

// Segments with at most this many ref points (or fewer than kBruteRatio * k) skip the grid.
constexpr int64_t kBruteMax = 256;
constexpr int64_t kBruteRatio = 8;
// Up to this k a sorted array with insertion beats a heap.
constexpr int64_t kSortedListMax = 32;

template <typename scalar_t>
struct Neighbour {
  scalar_t d;
  int64_t i;
  bool operator<(const Neighbour& o) const { return d < o.d || (d == o.d && i < o.i); }
};

// The k smallest (distance, index) pairs offered so far. Small k: a sorted array; large k: a
// max-heap. `bound()` is the distance a candidate must not exceed to matter (+inf until full).
template <typename scalar_t>
class Selector {
 public:
  explicit Selector(int64_t k) : k_(k), items_(k) {}
  void reset() {
    n_ = 0;
    bound_ = std::numeric_limits<scalar_t>::infinity();
  }
  // Kept in a member rather than derived from worst(): the offer loops read it per candidate.
  scalar_t bound() const { return bound_; }
  void offer(scalar_t d, int64_t i) {
    const Neighbour<scalar_t> c{d, i};
    if (n_ == k_ && !(c < worst())) return;
    if (k_ <= kSortedListMax) {
      int64_t j = n_ < k_ ? n_++ : k_ - 1;
      for (; j > 0 && c < items_[j - 1]; --j) items_[j] = items_[j - 1];
      items_[j] = c;
    } else if (n_ < k_) {
      items_[n_++] = c;
      std::push_heap(items_.begin(), items_.begin() + n_);
    } else {
      std::pop_heap(items_.begin(), items_.end());
      items_.back() = c;
      std::push_heap(items_.begin(), items_.end());
    }
    if (n_ == k_) bound_ = worst().d;
  }
  // Writes the neighbours ascending; slots past n_ keep their -1 / +inf fill.
  void write(int64_t* idx, scalar_t* dist) {
    if (k_ > kSortedListMax) std::sort(items_.begin(), items_.begin() + n_);
    for (int64_t j = 0; j < n_; ++j) {
      idx[j] = items_[j].i;
      dist[j] = items_[j].d;
    }
  }

 private:
  const Neighbour<scalar_t>& worst() const { return k_ <= kSortedListMax ? items_[k_ - 1] : items_[0]; }
  int64_t k_, n_ = 0;
  scalar_t bound_ = std::numeric_limits<scalar_t>::infinity();
  std::vector<Neighbour<scalar_t>> items_;
};

// Points in structure-of-arrays form, so distances to a run of them vectorize.
template <typename scalar_t>
struct Coords {
  std::vector<scalar_t> x, y, z;
  void resize(int64_t n) { x.resize(n); y.resize(n); z.resize(n); }
  void set(int64_t slot, const scalar_t* p) { x[slot] = p[0]; y[slot] = p[1]; z[slot] = p[2]; }
  void set(int64_t slot, const Coords& from, int64_t from_slot) {
    x[slot] = from.x[from_slot]; y[slot] = from.y[from_slot]; z[slot] = from.z[from_slot];
  }
};

// The ref points of a block of cells, copied together so one query's distances to all of them are
// one vectorized run.
template <typename scalar_t>
struct Block {
  Coords<scalar_t> xyz;
  std::vector<int64_t> row;
  int64_t n = 0;
};

// Offers points first .. first + n - 1 of `c` (ref rows row_of(j)) to the selector: distances in
// blocks computed branch-free (vectorized), then only those within the bound are offered.
template <typename scalar_t, typename RowOf>
inline void offer_run(const scalar_t* q, const Coords<scalar_t>& c, int64_t first, int64_t n, RowOf&& row_of,
                      Selector<scalar_t>& sel) {
  constexpr int64_t kBlock = 64;
  scalar_t d[kBlock];
  for (int64_t b = 0; b < n; b += kBlock) {
    const int64_t len = std::min(kBlock, n - b);
    const scalar_t* x = c.x.data() + first + b;
    const scalar_t* y = c.y.data() + first + b;
    const scalar_t* z = c.z.data() + first + b;
    for (int64_t j = 0; j < len; ++j) d[j] = sq_dist_cpu<scalar_t>(q[0] - x[j], q[1] - y[j], q[2] - z[j]);
    scalar_t bound = sel.bound();
    for (int64_t j = 0; j < len; ++j)
      if (d[j] <= bound) {
        sel.offer(d[j], row_of(first + b + j));
        bound = sel.bound();
      }
  }
}

// One segment's ref points sorted by cell: the points of cell c are slots cell_start[c] ..
// cell_start[c + 1] - 1 of `xyz` / `row` (row = global ref row, ascending within a cell).
template <typename scalar_t>
struct Grid {
  knn_grid::Shape shape;
  std::vector<int64_t> cell_start;
  Coords<scalar_t> xyz;
  std::vector<int64_t> row;

  Grid(const scalar_t* ref, int64_t begin, int64_t end, int64_t k) {
    const int64_t n = end - begin;
    float lo[3], hi[3];
    for (int a = 0; a < 3; ++a) lo[a] = hi[a] = (float)ref[3 * begin + a];
    for (int64_t p = begin; p < end; ++p)
      for (int a = 0; a < 3; ++a) {
        lo[a] = std::min(lo[a], (float)ref[3 * p + a]);
        hi[a] = std::max(hi[a], (float)ref[3 * p + a]);
      }
    shape = knn_grid::make_shape(lo, hi, n, knn_grid::points_per_cell_cpu(k));
    const int64_t cells = (int64_t)shape.dims[0] * shape.dims[1] * shape.dims[2];
    std::vector<int64_t> cell(n);
    cell_start.assign(cells + 1, 0);
    for (int64_t p = 0; p < n; ++p) {
      const scalar_t* x = ref + 3 * (begin + p);
      cell[p] = knn_grid::cell_id(shape, knn_grid::cell_coord(shape, 0, (float)x[0]),
                                  knn_grid::cell_coord(shape, 1, (float)x[1]),
                                  knn_grid::cell_coord(shape, 2, (float)x[2]));
      ++cell_start[cell[p] + 1];
    }
    for (int64_t c = 0; c < cells; ++c) cell_start[c + 1] += cell_start[c];
    std::vector<int64_t> fill(cell_start.begin(), cell_start.end() - 1);
    xyz.resize(n);
    row.resize(n);
    for (int64_t p = 0; p < n; ++p) {
      const int64_t slot = fill[cell[p]]++;
      xyz.set(slot, ref + 3 * (begin + p));
      row[slot] = begin + p;
    }
  }

  // Rings of cells outward from the query's cell, skipping cells farther than the current k-th
  // distance, until the unvisited rings are farther still.
  void search(const scalar_t* q, Selector<scalar_t>& sel) const {
    const knn_grid::Shape& s = shape;
    const float qf[3] = {(float)q[0], (float)q[1], (float)q[2]};
    const int32_t c[3] = {knn_grid::cell_coord(s, 0, qf[0]), knn_grid::cell_coord(s, 1, qf[1]),
                          knn_grid::cell_coord(s, 2, qf[2])};
    const float slk = knn_grid::slack(s, qf);
    for (int32_t r = 0;; ++r) {
      const int32_t z0 = std::max(c[2] - r, 0), z1 = std::min(c[2] + r, s.dims[2] - 1);
      const int32_t y0 = std::max(c[1] - r, 0), y1 = std::min(c[1] + r, s.dims[1] - 1);
      for (int32_t z = z0; z <= z1; ++z) {
        const float gz = knn_grid::slab_gap(s, 2, qf[2], z, z, slk);
        for (int32_t y = y0; y <= y1; ++y) {
          const float gy = knn_grid::slab_gap(s, 1, qf[1], y, y, slk);
          const float gyz = gz * gz + gy * gy;
          if ((scalar_t)gyz > sel.bound()) continue;
          const bool whole_row = z == c[2] - r || z == c[2] + r || y == c[1] - r || y == c[1] + r;
          const int32_t step = whole_row ? 1 : 2 * r;
          for (int32_t x = c[0] - r; x <= c[0] + r; x += step) {
            if (x < 0 || x >= s.dims[0]) continue;
            const float gx = knn_grid::slab_gap(s, 0, qf[0], x, x, slk);
            if ((scalar_t)(gyz + gx * gx) > sel.bound()) continue;
            const int64_t cell = knn_grid::cell_id(s, x, y, z);
            offer_run(q, xyz, cell_start[cell], cell_start[cell + 1] - cell_start[cell],
                      [&](int64_t slot) { return row[slot]; }, sel);
          }
        }
      }
      if (knn_grid::cube_covers_grid(s, c, r)) return;
      if ((scalar_t)knn_grid::outside_bound2(s, qf, c, r, slk) > sel.bound()) return;
    }
  }

  // The points of the 3 x 3 x 3 cells around cell c (clamped to the grid), cell c's first so that a
  // query in it tightens its bound early.
  void gather_block(const int32_t c[3], Block<scalar_t>& block) const {
    const knn_grid::Shape& s = shape;
    const int64_t centre = knn_grid::cell_id(s, c[0], c[1], c[2]);
    block.n = 0;
    auto append = [&](int64_t cell) {
      const int64_t first = cell_start[cell], n = cell_start[cell + 1] - first;
      if (block.n + n > (int64_t)block.row.size()) {
        block.xyz.resize(2 * (block.n + n));
        block.row.resize(2 * (block.n + n));
      }
      for (int64_t j = 0; j < n; ++j) {
        block.xyz.set(block.n + j, xyz, first + j);
        block.row[block.n + j] = row[first + j];
      }
      block.n += n;
    };
    append(centre);
    for (int32_t z = std::max(c[2] - 1, 0); z <= std::min(c[2] + 1, s.dims[2] - 1); ++z)
      for (int32_t y = std::max(c[1] - 1, 0); y <= std::min(c[1] + 1, s.dims[1] - 1); ++y)
        for (int32_t x = std::max(c[0] - 1, 0); x <= std::min(c[0] + 1, s.dims[0] - 1); ++x) {
          const int64_t cell = knn_grid::cell_id(s, x, y, z);
          if (cell != centre) append(cell);
        }
  }

  // The k nearest of a query in cell c among the block gathered around c. False when points outside
  // the block could still be nearer (the caller then runs `search`): the same stopping rule as the
  // ring search after ring 1, so the result is the same.
  bool search_block(const scalar_t* q, const int32_t c[3], const Block<scalar_t>& block,
                    Selector<scalar_t>& sel) const {
    offer_run(q, block.xyz, 0, block.n, [&](int64_t j) { return block.row[j]; }, sel);
    if (knn_grid::cube_covers_grid(shape, c, 1)) return true;
    const float qf[3] = {(float)q[0], (float)q[1], (float)q[2]};
    return (scalar_t)knn_grid::outside_bound2(shape, qf, c, 1, knn_grid::slack(shape, qf)) > sel.bound();
  }
};

bool use_grid(int64_t num_ref, int64_t k) {
  return num_ref > kBruteMax && num_ref > kBruteRatio * k;
}

template <typename scalar_t>
void knn_kernel(const at::Tensor& query, const int32_t* qoff, const at::Tensor& ref, const int32_t* roff,
                int64_t segments, int64_t k, at::Tensor& idx, at::Tensor& dist) {
  const scalar_t* q = query.data_ptr<scalar_t>();
  const scalar_t* r = ref.data_ptr<scalar_t>();
  int64_t* out_idx = idx.data_ptr<int64_t>();
  scalar_t* out_dist = dist.data_ptr<scalar_t>();
  const int64_t m = query.size(0);

  // Brute-force segments: one pass over all query rows (grid segments' rows are skipped here).
  std::vector<int64_t> grid_segments;
  bool any_brute = false;
  for (int64_t s = 0; s < segments; ++s) {
    const int64_t n = roff[s] - segment_begin(roff, s);
    if (qoff[s] == segment_begin(qoff, s) || n == 0) continue;
    if (use_grid(n, k)) grid_segments.push_back(s);
    else any_brute = true;
  }
  if (any_brute) {
    Coords<scalar_t> refs;
    refs.resize(ref.size(0));
    for (int64_t j = 0; j < ref.size(0); ++j) refs.set(j, r + 3 * j);
    at::parallel_for(0, m, 64, [&](int64_t begin, int64_t end) {
      Selector<scalar_t> sel(k);
      int64_t s = segment_of(qoff, segments, begin);
      for (int64_t i = begin; i < end; ++i) {
        while (qoff[s] <= i) ++s;
        const int64_t r0 = segment_begin(roff, s), r1 = roff[s];
        if (r0 == r1 || use_grid(r1 - r0, k)) continue;
        sel.reset();
        offer_run(q + 3 * i, refs, r0, r1 - r0, [](int64_t j) { return j; }, sel);
        sel.write(out_idx + i * k, out_dist + i * k);
      }
    });
  }

  // Grid segments: each builds its grid, then searches its queries. For small k (cells hold about
  // k points) the queries are grouped by the cell they fall in and each cell's 3 x 3 x 3 block of
  // ref points is gathered once for all of them: it almost always holds their k nearest, else a
  // query runs the ring search. For larger k the block rarely suffices and grouping costs more than
  // it saves (measured: k = 16 on 128 x 700 patches ran 8 % slower), so queries run in order.
  // Many segments (the model's patches) run a segment per task; a few large ones (one cloud) split
  // their queries instead.
  const bool group_by_cell = k <= 9;
  auto search_segment = [&](int64_t s) {
    const int64_t q0 = segment_begin(qoff, s), q1 = qoff[s];
    const Grid<scalar_t> grid(r, segment_begin(roff, s), roff[s], k);
    if (!group_by_cell) {
      at::parallel_for(q0, q1, 64, [&](int64_t begin, int64_t end) {  // inline inside a parallel region
        Selector<scalar_t> sel(k);
        for (int64_t i = begin; i < end; ++i) {
          sel.reset();
          grid.search(q + 3 * i, sel);
          sel.write(out_idx + i * k, out_dist + i * k);
        }
      });
      return;
    }
    const knn_grid::Shape& shape = grid.shape;
    const int64_t cells = (int64_t)shape.dims[0] * shape.dims[1] * shape.dims[2];
    std::vector<int64_t> query_start(cells + 1, 0), query_cell(q1 - q0), by_cell(q1 - q0);
    for (int64_t i = q0; i < q1; ++i) {
      const scalar_t* p = q + 3 * i;
      query_cell[i - q0] = knn_grid::cell_id(shape, knn_grid::cell_coord(shape, 0, (float)p[0]),
                                             knn_grid::cell_coord(shape, 1, (float)p[1]),
                                             knn_grid::cell_coord(shape, 2, (float)p[2]));
      ++query_start[query_cell[i - q0] + 1];
    }
    for (int64_t c = 0; c < cells; ++c) query_start[c + 1] += query_start[c];
    std::vector<int64_t> fill(query_start.begin(), query_start.end() - 1);
    for (int64_t i = q0; i < q1; ++i) by_cell[fill[query_cell[i - q0]]++] = i;
    at::parallel_for(0, cells, 16, [&](int64_t begin, int64_t end) {  // inline inside a parallel region
      Selector<scalar_t> sel(k);
      Block<scalar_t> block;
      for (int64_t cell = begin; cell < end; ++cell) {
        if (query_start[cell] == query_start[cell + 1]) continue;
        const int32_t c[3] = {(int32_t)(cell % shape.dims[0]), (int32_t)(cell / shape.dims[0] % shape.dims[1]),
                              (int32_t)(cell / shape.dims[0] / shape.dims[1])};
        grid.gather_block(c, block);
        for (int64_t j = query_start[cell]; j < query_start[cell + 1]; ++j) {
          const int64_t i = by_cell[j];
          sel.reset();
          if (!grid.search_block(q + 3 * i, c, block, sel)) {
            sel.reset();
            grid.search(q + 3 * i, sel);
          }
          sel.write(out_idx + i * k, out_dist + i * k);
        }
      }
    });
  };
  const int64_t num_grids = (int64_t)grid_segments.size();
  if (num_grids >= 2 * at::get_num_threads()) {
    at::parallel_for(0, num_grids, 1, [&](int64_t begin, int64_t end) {
      for (int64_t g = begin; g < end; ++g) search_segment(grid_segments[g]);
    });
  } else {
    for (int64_t s : grid_segments) search_segment(s);
  }
}

void check_segments(const at::Tensor& offsets, const char* name, int64_t rows) {
  const int32_t* o = offsets.data_ptr<int32_t>();
  int64_t prev = 0;
  for (int64_t s = 0; s < offsets.numel(); ++s) {
    MSECNET_CHECK(o[s] >= prev, name, " must be non-decreasing cumulative segment ends (offsets[", s, "] = ", o[s],
                  " after ", prev, ")");
    prev = o[s];
  }
  MSECNET_CHECK(prev == rows, name, " must end at the number of rows (", rows, "), got ", prev);
}

std::tuple<at::Tensor, at::Tensor> knn_cpu(const at::Tensor& query, const at::Tensor& query_offsets,
                                           const at::Tensor& ref, const at::Tensor& ref_offsets, int64_t k) {
  check_points(query, "query");
  check_points(ref, "ref");
  MSECNET_CHECK(query.scalar_type() == ref.scalar_type(), "query (", query.scalar_type(), ") and ref (",
                ref.scalar_type(), ") must have the same dtype");
  MSECNET_CHECK(query.scalar_type() == at::kFloat || query.scalar_type() == at::kDouble,
                "knn on the CPU takes float32 or float64 points, got ", query.scalar_type());
  check_finite_points(query, "query");
  check_finite_points(ref, "ref");
  check_offsets(query_offsets, "query_offsets", query);
  check_offsets(ref_offsets, "ref_offsets", ref);
  MSECNET_CHECK(query_offsets.numel() == ref_offsets.numel(), "query_offsets has ", query_offsets.numel(),
                " segments but ref_offsets has ", ref_offsets.numel());
  MSECNET_CHECK(k > 0, "k must be positive, got ", k);
  check_segments(query_offsets, "query_offsets", query.size(0));
  check_segments(ref_offsets, "ref_offsets", ref.size(0));

  auto idx = at::full({query.size(0), k}, -1, query.options().dtype(at::kLong));
  auto dist = at::full({query.size(0), k}, std::numeric_limits<double>::infinity(), query.options());
  if (query.size(0) == 0 || ref.size(0) == 0) return {idx, dist};
  AT_DISPATCH_FLOATING_TYPES(query.scalar_type(), "msecnet_knn_cpu", [&] {
    knn_kernel<scalar_t>(query, query_offsets.data_ptr<int32_t>(), ref, ref_offsets.data_ptr<int32_t>(),
                         query_offsets.numel(), k, idx, dist);
  });
  return {idx, dist};
}

// Equal segments: the packed kernel with the offsets the sizes imply.
std::tuple<at::Tensor, at::Tensor> knn_batched_cpu(const at::Tensor& query, const at::Tensor& ref, int64_t k) {
  check_batched_knn_clouds(query, ref);
  MSECNET_CHECK(query.numel() / 3 < INT32_MAX && ref.numel() / 3 < INT32_MAX, "knn takes fewer than 2^31 points");
  const auto ends = at::arange(1, query.size(0) + 1, query.options().dtype(at::kInt));
  return knn_cpu(query.view({-1, 3}), ends * (int32_t)query.size(1), ref.view({-1, 3}), ends * (int32_t)ref.size(1), k);
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CPU, m) {
  m.impl("knn", &knn_cpu);
  m.impl("knn_batched", &knn_batched_cpu);
}

}  // namespace msecnet

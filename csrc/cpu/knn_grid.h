// Uniform-grid geometry shared by the CPU and CUDA kNN kernels (csrc/cpu/knn.cpp, csrc/cuda/knn.cu).
//
// A large segment's ref points are counting-sorted into cubic cells of edge h spanning the
// segment's bounding box; a query then visits rings of cells outward from its own cell and stops
// once the k-th distance is below the distance to the unvisited rings. The grid only prunes: every
// candidate's distance is computed exactly, so the result equals brute force bit for bit. Lower
// bounds are shrunk by a slack that covers the rounding of the cell assignment, so pruning never
// drops a point that rounding put in a neighbouring cell.
#pragma once
#include <c10/macros/Macros.h>
#include <cmath>
#include <cstdint>

namespace msecnet {
namespace knn_grid {

// Points per cell the grid aims at, by backend: small k wants small cells (tight pruning), large k
// fewer, fuller cells (fewer cells visited per query). On the CPU about k per cell measured fastest
// (benchmarks/bench_ops.py, 2026-12-13: kNN k=16 on 128 x 700 points 76 ms against 107 ms at k/5;
// real patches are surfaces, so most cells of a finer grid are empty). The CUDA kernels keep k/5,
// the value their GPU run was tested with.
C10_HOST_DEVICE inline int64_t clamp_cell_size(int64_t p) { return p < 3 ? 3 : (p > 64 ? 64 : p); }
C10_HOST_DEVICE inline int64_t points_per_cell_cpu(int64_t k) { return clamp_cell_size(k); }
C10_HOST_DEVICE inline int64_t points_per_cell_cuda(int64_t k) { return clamp_cell_size(k / 5); }

// Upper bound on the cell count of a segment of n points at `ppc` points per cell; callers
// allocate this many (the CUDA build knows it on the host before the bounding box exists).
C10_HOST_DEVICE inline int64_t max_cells(int64_t n, int64_t ppc) {
  return 2 * (n / ppc) + 8;
}

constexpr double kMaxExtent = 1e15, kMinExtent = 1e-15;

struct Shape {
  float origin[3];
  float h, inv_h;
  int32_t dims[3];
};

// Cell edge and counts for a bounding box [lo, hi]: about n / ppc cells, never more than
// max_cells(n, ppc). Flat axes (a plane, a line, one repeated point) get a single cell, so the
// budget goes to the axes that have extent.
C10_HOST_DEVICE inline Shape make_shape(const float lo[3], const float hi[3], int64_t n, int64_t ppc) {
  Shape s;
  const double target = (double)(n / ppc > 1 ? n / ppc : 1);
  const double cap = (double)max_cells(n, ppc);
  double ext[3], h = 0.0;
  for (int a = 0; a < 3; ++a) ext[a] = (double)hi[a] - (double)lo[a];
  // Axes shorter than the cell edge count as flat; recompute the edge over the rest (<= 3 rounds).
  bool flat[3] = {false, false, false};
  for (int round = 0; round < 3; ++round) {
    double vol = 1.0;
    int active = 0;
    for (int a = 0; a < 3; ++a)
      if (!flat[a] && ext[a] > 0.0) { vol *= ext[a]; ++active; }
    if (active == 0) break;
    h = active == 3 ? cbrt(vol / target) : (active == 2 ? sqrt(vol / target) : vol / target);
    bool changed = false;
    for (int a = 0; a < 3; ++a)
      if (!flat[a] && ext[a] < h) { flat[a] = true; changed = true; }
    if (!changed) break;
  }
  double emax = ext[0] > ext[1] ? ext[0] : ext[1];
  emax = emax > ext[2] ? emax : ext[2];
  // One cell (no pruning, brute force) where float geometry cannot be trusted: NaN/Inf or extents
  // whose squares overflow float (the gaps are squared in float) or whose 1 / h would.
  if (!(ext[0] <= kMaxExtent && ext[1] <= kMaxExtent && ext[2] <= kMaxExtent) || (emax > 0.0 && emax < kMinExtent)) {
    for (int a = 0; a < 3; ++a) { s.origin[a] = 0.0f; s.dims[a] = 1; }
    s.h = 1.0f;
    s.inv_h = 0.0f;  // every point in cell 0
    return s;
  }
  if (!(h > 0.0)) h = emax > 0.0 ? emax : 1.0;
  // Grow the edge until the count fits the allocation (floor(e / h) + 1 cells per axis).
  for (int iter = 0; iter < 64; ++iter) {
    double count = 1.0;
    for (int a = 0; a < 3; ++a) count *= floor(ext[a] / h) + 1.0;
    if (count <= cap) break;
    h *= 1.25;
  }
  for (int a = 0; a < 3; ++a) {
    s.origin[a] = lo[a];
    s.dims[a] = (int32_t)(floor(ext[a] / h) + 1.0);
  }
  s.h = (float)h;
  s.inv_h = (float)(1.0 / h);
  return s;
}

// Clamped in float before the cast: a query far outside the grid (c >= 2^31) must not overflow int.
C10_HOST_DEVICE inline int32_t cell_coord(const Shape& s, int a, float x) {
  const float c = (x - s.origin[a]) * s.inv_h;
  if (!(c > 0.0f)) return 0;
  return c >= (float)s.dims[a] ? s.dims[a] - 1 : (int32_t)c;
}

C10_HOST_DEVICE inline int64_t cell_id(const Shape& s, int32_t x, int32_t y, int32_t z) {
  return ((int64_t)z * s.dims[1] + y) * s.dims[0] + x;
}

// Rounding slack for lower bounds: a fraction of a cell plus a few hundred ulps of the coordinate
// magnitude (cell assignment rounds (x - origin) * inv_h in float).
C10_HOST_DEVICE inline float slack(const Shape& s, const float q[3]) {
  float m = 0.0f;
  for (int a = 0; a < 3; ++a) {
    const float v = fabsf(q[a]) + fabsf(s.origin[a]) + s.h * (float)s.dims[a];
    m = v > m ? v : m;
  }
  return 1e-3f * s.h + 2e-5f * m;
}

// Distance along one axis from q to the slab of cells [c0, c1] (inclusive), shrunk by the slack.
C10_HOST_DEVICE inline float slab_gap(const Shape& s, int a, float q, int32_t c0, int32_t c1, float slk) {
  const float lo = s.origin[a] + (float)c0 * s.h;
  const float hi = s.origin[a] + (float)(c1 + 1) * s.h;
  float g = q < lo ? lo - q : (q > hi ? q - hi : 0.0f);
  g -= slk;
  return g > 0.0f ? g : 0.0f;
}

// Lower bound (squared) on the distance from q to any point outside the cube of cells
// c - r .. c + r (clamped to the grid); +inf when the cube covers the whole grid.
C10_HOST_DEVICE inline float outside_bound2(const Shape& s, const float q[3], const int32_t c[3], int32_t r, float slk) {
  float best = INFINITY;
  for (int a = 0; a < 3; ++a) {
    if (c[a] - r > 0) {  // unvisited cells below
      float g = q[a] - (s.origin[a] + (float)(c[a] - r) * s.h) - slk;
      g = g > 0.0f ? g : 0.0f;
      best = g < best ? g : best;
    }
    if (c[a] + r < s.dims[a] - 1) {  // unvisited cells above
      float g = s.origin[a] + (float)(c[a] + r + 1) * s.h - q[a] - slk;
      g = g > 0.0f ? g : 0.0f;
      best = g < best ? g : best;
    }
  }
  return best * best;
}

C10_HOST_DEVICE inline bool cube_covers_grid(const Shape& s, const int32_t c[3], int32_t r) {
  return c[0] - r <= 0 && c[1] - r <= 0 && c[2] - r <= 0 && c[0] + r >= s.dims[0] - 1 &&
         c[1] + r >= s.dims[1] - 1 && c[2] + r >= s.dims[2] - 1;
}

}  // namespace knn_grid
}  // namespace msecnet

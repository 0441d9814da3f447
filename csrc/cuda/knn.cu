// k nearest neighbours on CUDA (msecnet::knn; semantics in msecnet/ops/neighbors.py).
//
// Every path orders candidates by the key (squared distance, ref row), so CPU and CUDA agree
// exactly and ties go to the lowest row. Distances are fp32 with rounded, uncontracted operations
// (__fmul_rn / __fadd_rn), the bits of the reference's dx*dx + dy*dy + dz*dz.
//
//  * Small segments (<= kBruteMax ref points): a block per tile of up to 128 queries of one
//    segment streams the segment's refs through shared memory.
//  * Large segments: a uniform grid per segment (csrc/cpu/knn_grid.h), built on the device with a
//    counting sort (bounding box -> cell counts -> scan -> scatter), then searched ring by ring.
//  * k <= 32: each thread keeps its query's K-best list in registers (K = 4, 9, 16 or 32 >= k).
//  * k > 32: a block per query selects the k smallest 64-bit keys (distance bits << 32 | row) with
//    an 8-bit radix select over its candidates (the whole segment, or the grid cells within a
//    radius that provably holds k points), writes them unsorted, and one segmented sort orders
//    every row. No k limit; scratch is one int64 per output slot.
// Packed segments: the host reads both offset arrays once (one device->host copy per call) to plan
// tiles and size the grids. Equal segments (knn_batched, the model's neighbourhoods) are planned on
// the device from the sizes alone: no host sync, so a model forward can be captured in a CUDA graph.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cstring>
#include <limits>
#include <type_traits>
#include <vector>

#include "common.h"
#include "cpu/knn_grid.h"

namespace msecnet {
namespace {

constexpr int64_t kBruteMax = 4096;   // ref points per segment up to which brute force is used
constexpr int64_t kBruteRatio = 8;    // ... or fewer than kBruteRatio * k
constexpr int kTileQueries = 128;     // queries per block (one thread each) for k <= 32
constexpr int kChunk = 1024;          // ref points staged in shared memory at a time
constexpr int64_t kSmallKMax = 32;
constexpr int64_t kNoKey = std::numeric_limits<int64_t>::max();

bool use_grid(int64_t num_ref, int64_t k) { return num_ref > kBruteMax && num_ref > kBruteRatio * k; }

// Queries per block: a thread each for k <= 32, a whole block each above (select_large_k).
int queries_per_tile(int64_t k) { return k <= kSmallKMax ? kTileQueries : 1; }

// A tile: queries q0 .. q1 - 1 of one segment; `a, b` = its ref rows r0, r1 (brute force) or
// (grid number, unused) for grid segments.
struct Tile {
  int32_t q0, q1, a, b;
};

// A large segment's grid: ref rows r0 .. r1 - 1, cells cell_base .. in the shared cell arrays.
struct GridSegment {
  int32_t r0, r1, cell_base, pad;
};

__device__ __forceinline__ float dist2(const float q[3], float x, float y, float z) {
  const float dx = __fsub_rn(q[0], x), dy = __fsub_rn(q[1], y), dz = __fsub_rn(q[2], z);
  return __fadd_rn(__fadd_rn(__fmul_rn(dx, dx), __fmul_rn(dy, dy)), __fmul_rn(dz, dz));
}

__device__ __forceinline__ bool key_less(float d, int32_t i, float d2, int32_t i2) {
  return d < d2 || (d == d2 && i < i2);
}

// ---------------------------------------------------------------------------------------------
// k <= 32: per-thread sorted lists in registers (fully unrolled, so no local memory).
template <int K>
struct RegList {
  float d[K];
  int32_t i[K];
  __device__ void init() {
#pragma unroll
    for (int j = 0; j < K; ++j) { d[j] = INFINITY; i[j] = INT32_MAX; }
  }
  __device__ float bound() const { return d[K - 1]; }
  __device__ void offer(float dc, int32_t ic) {
    if (!key_less(dc, ic, d[K - 1], i[K - 1])) return;
    d[K - 1] = dc;
    i[K - 1] = ic;
#pragma unroll
    for (int j = K - 1; j > 0; --j) {
      if (key_less(d[j], i[j], d[j - 1], i[j - 1])) {
        const float td = d[j]; d[j] = d[j - 1]; d[j - 1] = td;
        const int32_t ti = i[j]; i[j] = i[j - 1]; i[j - 1] = ti;
      }
    }
  }
  __device__ void write(int64_t k, int64_t row, int64_t* idx, float* dist) const {
#pragma unroll
    for (int j = 0; j < K; ++j) {
      if (j < k && i[j] != INT32_MAX) {
        idx[row * k + j] = i[j];
        dist[row * k + j] = d[j];
      }
    }
  }
};

template <typename scalar_t>
__device__ __forceinline__ void load_point(const scalar_t* p, int64_t row, float out[3]) {
  out[0] = static_cast<float>(p[3 * row]);
  out[1] = static_cast<float>(p[3 * row + 1]);
  out[2] = static_cast<float>(p[3 * row + 2]);
}

template <typename scalar_t, int K>
__global__ void __launch_bounds__(kTileQueries) brute_small_k(const scalar_t* __restrict__ query,
                                                              const scalar_t* __restrict__ ref,
                                                              const Tile* __restrict__ tiles, int64_t k,
                                                              int64_t* __restrict__ idx, float* __restrict__ dist) {
  __shared__ float sx[kChunk], sy[kChunk], sz[kChunk];
  const Tile t = tiles[blockIdx.x];
  const int64_t row = (int64_t)t.q0 + threadIdx.x;
  const bool active = row < t.q1;
  float q[3] = {0.f, 0.f, 0.f};
  if (active) load_point(query, row, q);
  RegList<K> list;
  list.init();
  for (int32_t c0 = t.a; c0 < t.b; c0 += kChunk) {
    const int32_t n = min(kChunk, t.b - c0);
    __syncthreads();
    for (int j = threadIdx.x; j < n; j += blockDim.x) {
      float p[3];
      load_point(ref, (int64_t)c0 + j, p);
      sx[j] = p[0]; sy[j] = p[1]; sz[j] = p[2];
    }
    __syncthreads();
    if (active) {
      // Candidates 32 at a time: a mask of those within the bound first, then only those are
      // offered. A warp then pays for as many insertions as its busiest lane takes in the run,
      // not for every candidate that any of its 32 lanes takes (nearly all of them early on).
      for (int j0 = 0; j0 < n; j0 += 32) {
        const int len = min(32, n - j0);
        const float bound = list.bound();
        unsigned take = 0;
#pragma unroll 8
        for (int t = 0; t < len; ++t) take |= (unsigned)(dist2(q, sx[j0 + t], sy[j0 + t], sz[j0 + t]) <= bound) << t;
        while (take) {
          const int j = j0 + __ffs(take) - 1;
          take &= take - 1;
          const float d = dist2(q, sx[j], sy[j], sz[j]);
          if (d <= list.bound()) list.offer(d, c0 + j);
        }
      }
    }
  }
  if (active) list.write(k, row, idx, dist);
}

// ---------------------------------------------------------------------------------------------
// Grid build: bounding box and shape per large segment, then a counting sort of its points.
template <typename scalar_t>
__global__ void __launch_bounds__(256) grid_shape(const scalar_t* __restrict__ ref, const GridSegment* __restrict__ segs,
                                                  int64_t k, knn_grid::Shape* __restrict__ shapes) {
  __shared__ float lo[3][256], hi[3][256];
  const GridSegment g = segs[blockIdx.x];
  float l[3] = {INFINITY, INFINITY, INFINITY}, h[3] = {-INFINITY, -INFINITY, -INFINITY};
  for (int64_t p = (int64_t)g.r0 + threadIdx.x; p < g.r1; p += blockDim.x) {
    float x[3];
    load_point(ref, p, x);
    for (int a = 0; a < 3; ++a) { l[a] = fminf(l[a], x[a]); h[a] = fmaxf(h[a], x[a]); }
  }
  for (int a = 0; a < 3; ++a) { lo[a][threadIdx.x] = l[a]; hi[a][threadIdx.x] = h[a]; }
  for (int w = blockDim.x / 2; w > 0; w /= 2) {
    __syncthreads();
    if (threadIdx.x < w)
      for (int a = 0; a < 3; ++a) {
        lo[a][threadIdx.x] = fminf(lo[a][threadIdx.x], lo[a][threadIdx.x + w]);
        hi[a][threadIdx.x] = fmaxf(hi[a][threadIdx.x], hi[a][threadIdx.x + w]);
      }
  }
  if (threadIdx.x == 0) {
    const float bl[3] = {lo[0][0], lo[1][0], lo[2][0]}, bh[3] = {hi[0][0], hi[1][0], hi[2][0]};
    shapes[blockIdx.x] = knn_grid::make_shape(bl, bh, (int64_t)g.r1 - g.r0, knn_grid::points_per_cell_cuda(k));
  }
}

template <typename scalar_t>
__device__ __forceinline__ int32_t point_cell(const knn_grid::Shape& s, const float x[3]) {
  return (int32_t)knn_grid::cell_id(s, knn_grid::cell_coord(s, 0, x[0]), knn_grid::cell_coord(s, 1, x[1]),
                                    knn_grid::cell_coord(s, 2, x[2]));
}

// blockIdx.y = grid segment; pass 0 counts points per cell, pass 1 scatters them (order within a
// cell is arbitrary: every comparison downstream uses the full (distance, row) key).
template <typename scalar_t, bool kScatter>
__global__ void __launch_bounds__(256) grid_fill(const scalar_t* __restrict__ ref, const GridSegment* __restrict__ segs,
                                                 const knn_grid::Shape* __restrict__ shapes, int32_t* __restrict__ counter,
                                                 float4* __restrict__ sorted) {
  const GridSegment g = segs[blockIdx.y];
  const knn_grid::Shape s = shapes[blockIdx.y];
  for (int64_t p = (int64_t)g.r0 + blockIdx.x * (int64_t)blockDim.x + threadIdx.x; p < g.r1;
       p += (int64_t)gridDim.x * blockDim.x) {
    float x[3];
    load_point(ref, p, x);
    const int32_t cell = g.cell_base + point_cell<scalar_t>(s, x);
    const int32_t slot = atomicAdd(&counter[cell], 1);
    if (kScatter) sorted[slot] = make_float4(x[0], x[1], x[2], __int_as_float((int32_t)p));
  }
}

// Ring search for k <= 32: thread per query.
template <typename scalar_t, int K>
__global__ void __launch_bounds__(kTileQueries) grid_small_k(const scalar_t* __restrict__ query,
                                                             const Tile* __restrict__ tiles,
                                                             const GridSegment* __restrict__ segs,
                                                             const knn_grid::Shape* __restrict__ shapes,
                                                             const int32_t* __restrict__ cell_start,
                                                             const float4* __restrict__ sorted, int64_t k,
                                                             int64_t* __restrict__ idx, float* __restrict__ dist) {
  const Tile t = tiles[blockIdx.x];
  const int64_t row = (int64_t)t.q0 + threadIdx.x;
  if (row >= t.q1) return;
  const knn_grid::Shape s = shapes[t.a];
  const int32_t* start = cell_start + segs[t.a].cell_base;
  float q[3];
  load_point(query, row, q);
  const int32_t c[3] = {knn_grid::cell_coord(s, 0, q[0]), knn_grid::cell_coord(s, 1, q[1]),
                        knn_grid::cell_coord(s, 2, q[2])};
  const float slk = knn_grid::slack(s, q);
  RegList<K> list;
  list.init();
  for (int32_t r = 0;; ++r) {
    const int32_t z0 = max(c[2] - r, 0), z1 = min(c[2] + r, s.dims[2] - 1);
    const int32_t y0 = max(c[1] - r, 0), y1 = min(c[1] + r, s.dims[1] - 1);
    for (int32_t z = z0; z <= z1; ++z) {
      const float gz = knn_grid::slab_gap(s, 2, q[2], z, z, slk);
      for (int32_t y = y0; y <= y1; ++y) {
        const float gy = knn_grid::slab_gap(s, 1, q[1], y, y, slk);
        const float gyz = gz * gz + gy * gy;
        if (gyz > list.bound()) continue;
        const bool whole_row = z == c[2] - r || z == c[2] + r || y == c[1] - r || y == c[1] + r;
        const int32_t step = whole_row ? 1 : 2 * r;
        for (int32_t x = c[0] - r; x <= c[0] + r; x += step) {
          if (x < 0 || x >= s.dims[0]) continue;
          const float gx = knn_grid::slab_gap(s, 0, q[0], x, x, slk);
          if (gyz + gx * gx > list.bound()) continue;
          const int64_t cell = knn_grid::cell_id(s, x, y, z);
          for (int32_t p = start[cell]; p < start[cell + 1]; ++p) {
            const float4 v = sorted[p];
            const float d = dist2(q, v.x, v.y, v.z);
            if (d <= list.bound()) list.offer(d, __float_as_int(v.w));
          }
        }
      }
    }
    if (knn_grid::cube_covers_grid(s, c, r)) break;
    if (knn_grid::outside_bound2(s, q, c, r, slk) > list.bound()) break;
  }
  list.write(k, row, idx, dist);
}

// ---------------------------------------------------------------------------------------------
// k > 32: a block per query, radix select over 64-bit keys. A whole block rather than a warp per
// query: patch extraction asks for a few hundred queries at a time, too few warps to fill the GPU.
constexpr int kSelectThreads = 256;  // threads per query; also the number of radix bins (8 bits)

__device__ __forceinline__ uint64_t make_key(float d, int32_t row) {
  return ((uint64_t)__float_as_uint(d) << 32) | (uint32_t)row;
}

struct SelectShared {
  int32_t hist[kSelectThreads];
  int32_t row_slot[kSelectThreads];  // grid rows of a chunk: sorted slot of the row's flat index 0
  int32_t row_end[kSelectThreads];   // ... and the flat index one past the row
  int32_t scratch[kSelectThreads / 32];
  int32_t digit, before, in_bin, count;
};

// Exclusive prefix sum of one value per thread over the block; `total` gets the block's sum.
// Every thread of the block must call it (it synchronises).
__device__ int32_t block_exclusive_scan(int32_t v, int32_t* scratch, int32_t& total) {
  const int lane = threadIdx.x & 31, warp = threadIdx.x >> 5;
  int32_t incl = v;
#pragma unroll
  for (int o = 1; o < 32; o <<= 1) {
    const int32_t u = __shfl_up_sync(0xffffffffu, incl, o);
    if (lane >= o) incl += u;
  }
  if (lane == 31) scratch[warp] = incl;
  __syncthreads();
  int32_t before = 0;
  total = 0;
#pragma unroll
  for (int w = 0; w < kSelectThreads / 32; ++w) {
    const int32_t s = scratch[w];
    before += w < warp ? s : 0;
    total += s;
  }
  __syncthreads();  // scratch is free again
  return before + incl - v;
}

// Candidates of one query, visited by the whole block with the same trip count in every thread
// (so fn(valid, key) may use warp collectives). Brute force: all refs of the segment.
template <typename scalar_t>
struct SegmentCandidates {
  const scalar_t* ref;
  int32_t r0, r1;
  template <typename Fn>
  __device__ void visit(const float q[3], SelectShared&, Fn&& fn) const {
    for (int32_t base = r0; base < r1; base += kSelectThreads) {
      const int32_t p = base + threadIdx.x;
      const bool valid = p < r1;
      float x[3] = {0.f, 0.f, 0.f};
      if (valid) load_point(ref, p, x);
      fn(valid, make_key(dist2(q, x[0], x[1], x[2]), p));
    }
  }
};

// Grid: points within radius rho (rho2 = rho^2) of the query. Rows (y, z) of the box [lo, hi]
// are trimmed to the cells along x that can reach the ball, then the block walks the rows' points
// as one flat range, a chunk of kSelectThreads rows at a time.
struct GridCandidates {
  const int32_t* start;
  const float4* sorted;
  knn_grid::Shape s;
  int32_t lo[3], hi[3];
  float rho2, slk;
  template <typename Fn>
  __device__ void visit(const float q[3], SelectShared& sh, Fn&& fn) const {
    const int32_t ny = hi[1] - lo[1] + 1, rows = ny * (hi[2] - lo[2] + 1);
    for (int32_t chunk = 0; chunk < rows; chunk += kSelectThreads) {
      const int32_t j = chunk + threadIdx.x;
      int32_t first = 0, len = 0;
      if (j < rows) {
        const int32_t y = lo[1] + j % ny, z = lo[2] + j / ny;
        const float gy = knn_grid::slab_gap(s, 1, q[1], y, y, slk), gz = knn_grid::slab_gap(s, 2, q[2], z, z, slk);
        const float gyz = gy * gy + gz * gz;
        if (gyz <= rho2) {
          const float half = sqrtf(rho2 - gyz) + slk;
          const int32_t x0 = max(knn_grid::cell_coord(s, 0, q[0] - half), lo[0]);
          const int32_t x1 = min(knn_grid::cell_coord(s, 0, q[0] + half), hi[0]);
          first = start[knn_grid::cell_id(s, x0, y, z)];
          len = max(start[knn_grid::cell_id(s, x1, y, z) + 1] - first, 0);
        }
      }
      int32_t total;
      const int32_t before = block_exclusive_scan(len, sh.scratch, total);
      sh.row_slot[threadIdx.x] = first - before;
      sh.row_end[threadIdx.x] = before + len;
      __syncthreads();
      for (int32_t base = 0; base < total; base += kSelectThreads) {
        const int32_t t = base + threadIdx.x;
        float4 v = make_float4(0.f, 0.f, 0.f, 0.f);
        if (t < total) {
          int32_t a = 0, b = kSelectThreads - 1;  // the first row ending after t
          while (a < b) {
            const int32_t mid = (a + b) / 2;
            if (sh.row_end[mid] > t) b = mid; else a = mid + 1;
          }
          v = sorted[sh.row_slot[a] + t];
        }
        const float d = dist2(q, v.x, v.y, v.z);
        fn(t < total && d <= rho2, make_key(d, __float_as_int(v.w)));
      }
      __syncthreads();  // the next chunk rewrites the row tables
    }
  }
};

// Writes the k smallest candidate keys of one query (unsorted) into keys[0 .. min(k, count)).
template <typename Candidates>
__device__ void select_keys(const Candidates& cand, const float q[3], int64_t k, SelectShared& sh,
                            int64_t* __restrict__ keys) {
  static_assert(kSelectThreads == 256, "one radix bin per thread");
  const int lane = threadIdx.x & 31;
  uint64_t prefix = 0, mask = 0;
  int64_t remaining = k;
  for (int shift = 56; shift >= 0; shift -= 8) {
    sh.hist[threadIdx.x] = 0;
    __syncthreads();
    cand.visit(q, sh, [&](bool valid, uint64_t key) {
      // One shared atomic per distinct digit of the warp: the first digits are mostly equal.
      const bool match = valid && (key & mask) == prefix;
      const int digit = (int)((key >> shift) & 255);
      const unsigned peers = __match_any_sync(0xffffffffu, match ? digit : 256 + lane);
      if (match && lane == __ffs(peers) - 1) atomicAdd(&sh.hist[digit], __popc(peers));
    });
    __syncthreads();
    const int32_t count = sh.hist[threadIdx.x];
    int32_t total;
    const int32_t excl = block_exclusive_scan(count, sh.scratch, total);
    if (shift == 56 && total <= remaining) break;  // at most k candidates: take them all
    if (excl < remaining && remaining <= (int64_t)excl + count) {  // the bin holding the k-th key
      sh.digit = threadIdx.x;
      sh.before = excl;
      sh.in_bin = count;
    }
    __syncthreads();
    remaining -= sh.before;
    prefix |= (uint64_t)sh.digit << shift;
    mask |= (uint64_t)255 << shift;
    const bool all_in = sh.in_bin == remaining;  // every key with this prefix is in
    __syncthreads();
    if (all_in) break;
  }
  if (threadIdx.x == 0) sh.count = 0;
  __syncthreads();
  cand.visit(q, sh, [&](bool valid, uint64_t key) {
    if (valid && (key & mask) <= prefix) keys[atomicAdd(&sh.count, 1)] = (int64_t)key;
  });
  __syncthreads();  // the shared state is reused by the tile's next query
}

template <typename scalar_t>
__global__ void __launch_bounds__(kSelectThreads) select_large_k(
    const scalar_t* __restrict__ query, const scalar_t* __restrict__ ref, const Tile* __restrict__ tiles,
    const GridSegment* __restrict__ segs, const knn_grid::Shape* __restrict__ shapes,
    const int32_t* __restrict__ cell_start, const float4* __restrict__ sorted, bool grid, int64_t k,
    int64_t* __restrict__ keys) {
  __shared__ SelectShared sh;
  const Tile t = tiles[blockIdx.x];
  for (int64_t row = t.q0; row < t.q1; ++row) {
    float q[3];
    load_point(query, row, q);
    if (!grid) {
      select_keys(SegmentCandidates<scalar_t>{ref, t.a, t.b}, q, k, sh, keys + row * k);
      continue;
    }
    GridCandidates cand;
    cand.s = shapes[t.a];
    cand.start = cell_start + segs[t.a].cell_base;
    cand.sorted = sorted;
    const knn_grid::Shape& s = cand.s;
    const int32_t c[3] = {knn_grid::cell_coord(s, 0, q[0]), knn_grid::cell_coord(s, 1, q[1]),
                          knn_grid::cell_coord(s, 2, q[2])};
    cand.slk = knn_grid::slack(s, q);
    // Smallest cube of cells around the query's cell holding >= k points (or the whole grid).
    int32_t r = 0;
    for (;; ++r) {
      const int32_t x0 = max(c[0] - r, 0), x1 = min(c[0] + r, s.dims[0] - 1);
      const int32_t y0 = max(c[1] - r, 0), y1 = min(c[1] + r, s.dims[1] - 1);
      const int32_t z0 = max(c[2] - r, 0), z1 = min(c[2] + r, s.dims[2] - 1);
      const int32_t ny = y1 - y0 + 1, rows = ny * (z1 - z0 + 1);
      int32_t count = 0, total;
      for (int32_t j = threadIdx.x; j < rows; j += kSelectThreads) {
        const int32_t y = y0 + j % ny, z = z0 + j / ny;
        count += cand.start[knn_grid::cell_id(s, x1, y, z) + 1] - cand.start[knn_grid::cell_id(s, x0, y, z)];
      }
      block_exclusive_scan(count, sh.scratch, total);
      if (total >= k || knn_grid::cube_covers_grid(s, c, r)) break;
    }
    // Its points lie within rho of the query (farthest corner of the cube, widened by the slack),
    // so the k nearest do too; the candidates are the points within rho. The 1e-4 widening keeps
    // every point that can be among the k nearest inside the trimmed rows despite rounding.
    float rho2 = 0.f;
    for (int a = 0; a < 3; ++a) {
      const float lo = s.origin[a] + (float)max(c[a] - r, 0) * s.h - cand.slk;
      const float hi = s.origin[a] + (float)(min(c[a] + r, s.dims[a] - 1) + 1) * s.h + cand.slk;
      const float g = fmaxf(fabsf(q[a] - lo), fabsf(hi - q[a]));
      rho2 += g * g;
    }
    rho2 *= 1.0001f;
    const float rho = sqrtf(rho2) + cand.slk;
    for (int a = 0; a < 3; ++a) {
      cand.lo[a] = knn_grid::cell_coord(s, a, q[a] - rho);
      cand.hi[a] = knn_grid::cell_coord(s, a, q[a] + rho);
    }
    cand.rho2 = rho2;
    select_keys(cand, q, k, sh, keys + row * k);
  }
}

__global__ void decode_keys(const int64_t* __restrict__ keys, int64_t total, int64_t* __restrict__ idx,
                            float* __restrict__ dist) {
  for (int64_t j = blockIdx.x * (int64_t)blockDim.x + threadIdx.x; j < total; j += (int64_t)gridDim.x * blockDim.x) {
    const int64_t key = keys[j];
    if (key == kNoKey) continue;
    idx[j] = key & 0xffffffff;
    dist[j] = __uint_as_float((uint32_t)(key >> 32));
  }
}

// ---------------------------------------------------------------------------------------------
// Host side.
// Calls fn(scalar_t{}) for the CUDA point dtypes (float64 is refused before this).
template <typename Fn>
void dispatch_points(at::ScalarType st, Fn&& fn) {
  switch (st) {
    case at::kFloat: fn(float{}); break;
    case at::kHalf: fn(at::Half{}); break;
    case at::kBFloat16: fn(at::BFloat16{}); break;
    default: MSECNET_CHECK(false, "unsupported dtype ", st);
  }
}

template <typename T>
at::Tensor upload(const std::vector<T>& host, const at::Device& device) {
  static_assert(sizeof(T) % sizeof(int32_t) == 0, "tables are int32 records");
  const int64_t words = (int64_t)(host.size() * sizeof(T) / sizeof(int32_t));
  auto staged = at::empty({words}, at::TensorOptions().dtype(at::kInt).pinned_memory(true));
  if (words) std::memcpy(staged.data_ptr<int32_t>(), host.data(), words * sizeof(int32_t));
  return staged.to(device, /*non_blocking=*/true);
}

void add_tiles(std::vector<Tile>& tiles, int64_t q0, int64_t q1, int32_t a, int32_t b, int per_tile) {
  for (int64_t t = q0; t < q1; t += per_tile)
    tiles.push_back({(int32_t)t, (int32_t)std::min<int64_t>(t + per_tile, q1), a, b});
}

template <typename scalar_t>
void launch_small_k(int64_t k, const scalar_t* q, const scalar_t* r, const at::Tensor& brute_tiles, int64_t nb,
                    const at::Tensor& grid_tiles, int64_t ng, const GridSegment* segs, const knn_grid::Shape* shapes,
                    const int32_t* start, const float4* sorted, int64_t* idx, float* dist, cudaStream_t stream) {
  auto launch = [&](auto kconst) {
    constexpr int K = decltype(kconst)::value;
    if (nb) {
      brute_small_k<scalar_t, K><<<nb, kTileQueries, 0, stream>>>(
          q, r, reinterpret_cast<const Tile*>(brute_tiles.data_ptr<int32_t>()), k, idx, dist);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (ng) {
      grid_small_k<scalar_t, K><<<ng, kTileQueries, 0, stream>>>(
          q, reinterpret_cast<const Tile*>(grid_tiles.data_ptr<int32_t>()), segs, shapes, start, sorted, k, idx, dist);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
  };
  if (k <= 4) launch(std::integral_constant<int, 4>());
  else if (k <= 9) launch(std::integral_constant<int, 9>());
  else if (k <= 16) launch(std::integral_constant<int, 16>());
  else launch(std::integral_constant<int, 32>());
}

// A call's work: the tiles of queries each block takes (brute force or grid search) and the grid
// segments (ref rows and cell range of each grid).
struct Plan {
  at::Tensor brute_tiles, grid_tiles, segs;
  int64_t num_brute = 0, num_grid_tiles = 0, num_grids = 0, cells = 0, max_rows = 0;
};

// Packed segments: the host reads both offset arrays (the call's one device->host copy) and uploads
// the tables.
Plan plan_packed(const at::Tensor& query_offsets, const at::Tensor& ref_offsets, int64_t m, int64_t n, int64_t k) {
  const int64_t segments = query_offsets.numel();
  const auto offsets = at::cat({query_offsets, ref_offsets}).cpu();
  const int32_t* qoff = offsets.data_ptr<int32_t>();
  const int32_t* roff = qoff + segments;
  const int per_tile = queries_per_tile(k);
  std::vector<Tile> brute, gridq;
  std::vector<GridSegment> segs;
  Plan plan;
  int64_t prev_q = 0, prev_r = 0;
  for (int64_t s = 0; s < segments; ++s) {
    const int64_t q0 = s ? qoff[s - 1] : 0, q1 = qoff[s], r0 = s ? roff[s - 1] : 0, r1 = roff[s];
    MSECNET_CHECK(q1 >= prev_q && r1 >= prev_r, "offsets must be non-decreasing cumulative segment ends (segment ", s, ")");
    prev_q = q1;
    prev_r = r1;
    if (q0 == q1 || r0 == r1) continue;
    if (!use_grid(r1 - r0, k)) {
      add_tiles(brute, q0, q1, (int32_t)r0, (int32_t)r1, per_tile);
    } else {
      add_tiles(gridq, q0, q1, (int32_t)segs.size(), 0, per_tile);
      segs.push_back({(int32_t)r0, (int32_t)r1, (int32_t)plan.cells, 0});
      plan.cells += knn_grid::max_cells(r1 - r0, knn_grid::points_per_cell_cuda(k)) + 1;
      plan.max_rows = std::max<int64_t>(plan.max_rows, r1 - r0);
    }
  }
  MSECNET_CHECK(prev_q == m, "query_offsets must end at the number of query rows (", m, "), got ", prev_q);
  MSECNET_CHECK(prev_r == n, "ref_offsets must end at the number of ref rows (", n, "), got ", prev_r);
  MSECNET_CHECK(plan.cells < INT32_MAX, "too many grid cells");
  const auto device = query_offsets.device();
  plan.brute_tiles = upload(brute, device);
  plan.grid_tiles = upload(gridq, device);
  plan.segs = upload(segs, device);
  plan.num_brute = (int64_t)brute.size();
  plan.num_grid_tiles = (int64_t)gridq.size();
  plan.num_grids = (int64_t)segs.size();
  return plan;
}

// Equal segments (B clouds of M queries and N refs): the tables follow from the sizes, written on
// the device, so the call never waits for the GPU (and can be captured in a CUDA graph).
__global__ void uniform_plan(int32_t batch, int32_t m, int32_t n, int32_t tiles_per_segment, int32_t per_tile,
                             bool grid, int32_t cells_per_grid, Tile* __restrict__ tiles,
                             GridSegment* __restrict__ segs) {
  const int64_t t = blockIdx.x * (int64_t)blockDim.x + threadIdx.x;
  if (t >= (int64_t)batch * tiles_per_segment) return;
  const int32_t s = (int32_t)(t / tiles_per_segment), j = (int32_t)(t % tiles_per_segment);
  const int32_t q0 = s * m + j * per_tile, q1 = min(q0 + per_tile, (s + 1) * m);
  tiles[t] = grid ? Tile{q0, q1, s, 0} : Tile{q0, q1, s * n, (s + 1) * n};
  if (grid && j == 0) segs[s] = GridSegment{s * n, (s + 1) * n, s * cells_per_grid, 0};
}

Plan plan_uniform(int64_t batch, int64_t m, int64_t n, int64_t k, const at::Tensor& like, cudaStream_t stream) {
  Plan plan;
  const int per_tile = queries_per_tile(k);
  const int64_t tiles_per_segment = (m + per_tile - 1) / per_tile, tiles = batch * tiles_per_segment;
  const bool grid = use_grid(n, k);
  const int64_t cells_per_grid = grid ? knn_grid::max_cells(n, knn_grid::points_per_cell_cuda(k)) + 1 : 0;
  MSECNET_CHECK(batch * cells_per_grid < INT32_MAX, "too many grid cells");
  const auto opts = like.options().dtype(at::kInt);
  at::Tensor table = at::empty({tiles * 4}, opts), segs = at::empty({grid ? batch * 4 : 0}, opts);
  if (tiles) {
    uniform_plan<<<(unsigned)((tiles + 255) / 256), 256, 0, stream>>>(
        (int32_t)batch, (int32_t)m, (int32_t)n, (int32_t)tiles_per_segment, per_tile, grid, (int32_t)cells_per_grid,
        reinterpret_cast<Tile*>(table.data_ptr<int32_t>()), reinterpret_cast<GridSegment*>(segs.data_ptr<int32_t>()));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  (grid ? plan.grid_tiles : plan.brute_tiles) = table;
  (grid ? plan.num_grid_tiles : plan.num_brute) = tiles;
  plan.segs = segs;
  plan.num_grids = grid ? batch : 0;
  plan.cells = batch * cells_per_grid;
  plan.max_rows = grid ? n : 0;
  return plan;
}

// Runs a plan: builds the grids it names, then searches (registers for k <= 32, radix select above).
void run_plan(const Plan& plan, const at::Tensor& query, const at::Tensor& ref, int64_t k, at::Tensor& idx,
              at::Tensor& dist, cudaStream_t stream) {
  const auto st = query.scalar_type();
  const int64_t m = query.size(0), ng = plan.num_grids;
  const GridSegment* seg_ptr = reinterpret_cast<const GridSegment*>(plan.segs.data_ptr<int32_t>());
  at::Tensor shapes, cell_start, sorted;
  if (ng) {
    shapes = at::empty({ng * (int64_t)sizeof(knn_grid::Shape)}, query.options().dtype(at::kByte));
    auto counter = at::zeros({plan.cells}, query.options().dtype(at::kInt));
    sorted = at::empty({ref.size(0) * 4}, query.options().dtype(at::kFloat));
    auto* shape_ptr = reinterpret_cast<knn_grid::Shape*>(shapes.data_ptr<uint8_t>());
    const dim3 fill_grid((unsigned)std::min<int64_t>((plan.max_rows + 255) / 256, 4096), (unsigned)ng);
    dispatch_points(st, [&](auto tag) {
      using scalar_t = decltype(tag);
      const scalar_t* r = ref.data_ptr<scalar_t>();
      grid_shape<scalar_t><<<ng, 256, 0, stream>>>(r, seg_ptr, k, shape_ptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      grid_fill<scalar_t, false><<<fill_grid, 256, 0, stream>>>(r, seg_ptr, shape_ptr, counter.data_ptr<int32_t>(), nullptr);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
      cell_start = at::zeros({plan.cells + 1}, counter.options());
      cell_start.narrow(0, 1, plan.cells).copy_(counter.cumsum(0, at::kInt));
      auto cursor = cell_start.narrow(0, 0, plan.cells).clone();
      grid_fill<scalar_t, true><<<fill_grid, 256, 0, stream>>>(r, seg_ptr, shape_ptr, cursor.data_ptr<int32_t>(),
                                                              reinterpret_cast<float4*>(sorted.data_ptr<float>()));
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  }
  const knn_grid::Shape* shape_ptr = ng ? reinterpret_cast<const knn_grid::Shape*>(shapes.data_ptr<uint8_t>()) : nullptr;
  const int32_t* start_ptr = ng ? cell_start.data_ptr<int32_t>() : nullptr;
  const float4* sorted_ptr = ng ? reinterpret_cast<const float4*>(sorted.data_ptr<float>()) : nullptr;

  dispatch_points(st, [&](auto tag) {
    using scalar_t = decltype(tag);
    const scalar_t* q = query.data_ptr<scalar_t>();
    const scalar_t* r = ref.data_ptr<scalar_t>();
    if (k <= kSmallKMax) {
      launch_small_k<scalar_t>(k, q, r, plan.brute_tiles, plan.num_brute, plan.grid_tiles, plan.num_grid_tiles,
                               seg_ptr, shape_ptr, start_ptr, sorted_ptr, idx.data_ptr<int64_t>(),
                               dist.data_ptr<float>(), stream);
      return;
    }
    auto keys = at::full({m, k}, kNoKey, idx.options());
    if (plan.num_brute) {
      select_large_k<scalar_t><<<plan.num_brute, kSelectThreads, 0, stream>>>(
          q, r, reinterpret_cast<const Tile*>(plan.brute_tiles.data_ptr<int32_t>()), seg_ptr, shape_ptr, start_ptr,
          sorted_ptr, false, k, keys.data_ptr<int64_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    if (plan.num_grid_tiles) {
      select_large_k<scalar_t><<<plan.num_grid_tiles, kSelectThreads, 0, stream>>>(
          q, r, reinterpret_cast<const Tile*>(plan.grid_tiles.data_ptr<int32_t>()), seg_ptr, shape_ptr, start_ptr,
          sorted_ptr, true, k, keys.data_ptr<int64_t>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    }
    keys = std::get<0>(keys.sort(/*dim=*/1));
    const int64_t total = m * k;
    decode_keys<<<(unsigned)std::min<int64_t>((total + 255) / 256, 65535), 256, 0, stream>>>(
        keys.data_ptr<int64_t>(), total, idx.data_ptr<int64_t>(), dist.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
}

void check_pair(const at::Tensor& query, const at::Tensor& ref, int64_t k) {
  MSECNET_CHECK(query.device() == ref.device(), "query is on ", query.device(), " but ref is on ", ref.device());
  MSECNET_CHECK(query.scalar_type() == ref.scalar_type(), "query (", query.scalar_type(), ") and ref (",
                ref.scalar_type(), ") must have the same dtype");
  const auto st = query.scalar_type();
  MSECNET_CHECK(st == at::kFloat || st == at::kHalf || st == at::kBFloat16,
                "knn on CUDA takes float32, float16 or bfloat16 points, got ", st,
                " (run float64 on the CPU or convert to float32)");
  MSECNET_CHECK(k > 0, "k must be positive, got ", k);
  MSECNET_CHECK(query.numel() / 3 < INT32_MAX && ref.numel() / 3 < INT32_MAX, "knn takes fewer than 2^31 points");
}

std::tuple<at::Tensor, at::Tensor> empty_result(int64_t m, int64_t k, const at::Tensor& like) {
  return {at::full({m, k}, -1, like.options().dtype(at::kLong)),
          at::full({m, k}, std::numeric_limits<float>::infinity(), like.options().dtype(at::kFloat))};
}

std::tuple<at::Tensor, at::Tensor> knn_cuda(const at::Tensor& query, const at::Tensor& query_offsets,
                                            const at::Tensor& ref, const at::Tensor& ref_offsets, int64_t k) {
  check_points(query, "query");
  check_points(ref, "ref");
  check_pair(query, ref, k);
  check_offsets(query_offsets, "query_offsets", query);
  check_offsets(ref_offsets, "ref_offsets", ref);
  MSECNET_CHECK(query_offsets.numel() == ref_offsets.numel(), "query_offsets has ", query_offsets.numel(),
                " segments but ref_offsets has ", ref_offsets.numel());
  const c10::cuda::CUDAGuard guard(query.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  auto [idx, dist] = empty_result(query.size(0), k, query);
  if (query.size(0) == 0 || ref.size(0) == 0) return {idx, dist};
  run_plan(plan_packed(query_offsets, ref_offsets, query.size(0), ref.size(0), k), query, ref, k, idx, dist, stream);
  return {idx, dist};
}

std::tuple<at::Tensor, at::Tensor> knn_batched_cuda(const at::Tensor& query, const at::Tensor& ref, int64_t k) {
  check_batched_knn_clouds(query, ref);
  check_pair(query, ref, k);
  const c10::cuda::CUDAGuard guard(query.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int64_t batch = query.size(0), m = query.size(1), n = ref.size(1);
  auto [idx, dist] = empty_result(batch * m, k, query);
  if (batch * m == 0 || n == 0) return {idx, dist};
  run_plan(plan_uniform(batch, m, n, k, query, stream), query.view({-1, 3}), ref.view({-1, 3}), k, idx, dist, stream);
  return {idx, dist};
}

}  // namespace

TORCH_LIBRARY_IMPL(msecnet, CUDA, m) {
  m.impl("knn", &knn_cuda);
  m.impl("knn_batched", &knn_batched_cuda);
}

}  // namespace msecnet

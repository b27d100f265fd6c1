// Fixed-capacity neighbour tables on the CPU, same contract as the pure-torch reference
// (torchsph.spatial): sources hashed into cells (size `radius` on open axes, L / n on
// periodic axes), sorted by cell key, and for each query the 3^(dim-1) runs of three
// x-adjacent cells are scanned; pairs with |x_q - x_s| < radius (minimum image on periodic
// axes) are kept, sorted ascending per query, padded with the sentinel Ns. `count` is the
// true count (may exceed K).
//
// Speed: queries are processed in cell order, one cell at a time, each thread a range of
// whole cells. A dense table of cell starts gives the stencil's slices of sorted sources
// once per cell; every query of the cell scans those structure-of-arrays slices in place
// and writes its row directly. Built with AVX2 (the default where torch reports AVX2, see
// torchsph/ops/build.py), the scan takes 8 candidates at a time with the slice's tail
// masked off and packs the hits by a permutation, and the row is sorted by rank: neither
// branches on the data. Without AVX2: SSE2 or scalar compare, and insertion sort.
// 44,649 points, 2 threads: 26-28 -> 8-10 ms (benchmarks/neighbors.py; README).
//
// Parallel loops: common/parallel.h (torch's own OpenMP threads where torch runs on GNU
// OpenMP, else short-lived std::threads), as many as torch.get_num_threads(); never a second
// OpenMP runtime, whose idle threads would spin-wait beside torch's. The kernel starts no
// torch parallel op itself (outputs are allocated empty and written here).
#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <functional>
#include <limits>
#include <mutex>
#include <thread>
#include <vector>
#if defined(__AVX2__)
#include <immintrin.h>
#elif defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "common/parallel.h"

namespace {

constexpr int64_t kInactiveKey = std::numeric_limits<int64_t>::max();

// The grid: origin, cell size and cells per axis (float64, as in the torch reference), and
// the periods (0 = open axis).
struct Grid {
  int dim = 3;
  double lo[3] = {0, 0, 0}, cell[3] = {1, 1, 1}, period[3] = {0, 0, 0};
  int64_t dims[3] = {1, 1, 1};
  int64_t stride1 = 1, stride2 = 1, n_cells = 1;

  void finish() {
    for (int a = dim; a < 3; ++a) dims[a] = 1;
    stride1 = dims[0];
    stride2 = dims[0] * dims[1];
    n_cells = stride2 * dims[2];
  }
  int64_t coord(int a, double x) const {
    const double t = std::floor((x - lo[a]) / cell[a]);
    const int64_t c = (t > -9.0e18 && t < 9.0e18) ? static_cast<int64_t>(t) : 0;  // NaN/huge: any cell
    if (period[a] > 0) return ((c % dims[a]) + dims[a]) % dims[a];
    return std::min(std::max(c, int64_t(1)), dims[a] - 2);
  }
  template <typename scalar_t>
  int64_t key(const scalar_t* x, int64_t b) const {
    int64_t k = coord(0, x[0]) + coord(1, x[1]) * stride1 + b * n_cells;
    if (dim == 3) k += coord(2, x[2]) * stride2;
    return k;
  }
};

// Keys of n points; inactive points get kInactiveKey.
template <typename scalar_t>
std::vector<int64_t> point_keys(const Grid& g, const scalar_t* x, int64_t n, const int64_t* batch, const bool* act) {
  std::vector<int64_t> keys(n);
  torchsph_threads::parallel_chunks(n, 4096, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i)
      keys[i] = (act && !act[i]) ? kInactiveKey : g.key(x + i * g.dim, batch ? batch[i] : 0);
  });
  return keys;
}

// Stable order of the points by key: counting sort when the cells are few compared to the
// points (the usual dense case), else a comparison sort.
std::vector<int64_t> order_by_key(const std::vector<int64_t>& keys, int64_t total_cells) {
  const int64_t n = static_cast<int64_t>(keys.size());
  std::vector<int64_t> order(n);
  if (total_cells <= 8 * n + (int64_t(1) << 20)) {
    std::vector<int64_t> start(total_cells + 1, 0);
    int64_t n_inactive_start = 0;
    for (int64_t i = 0; i < n; ++i)
      if (keys[i] != kInactiveKey) ++start[keys[i]], ++n_inactive_start;
    int64_t run = 0;
    for (int64_t c = 0; c < total_cells; ++c) {
      const int64_t k = start[c];
      start[c] = run;
      run += k;
    }
    for (int64_t i = 0; i < n; ++i) order[keys[i] == kInactiveKey ? n_inactive_start++ : start[keys[i]]++] = i;
  } else {
    for (int64_t i = 0; i < n; ++i) order[i] = i;
    std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) { return keys[a] < keys[b]; });
  }
  return order;
}

// The neighbour-cell stencil of one query cell: 3^(dim-1) runs along x, each one or two
// contiguous key ranges [k_first, k_last] (two when a periodic x run crosses the seam).
struct Stencil {
  int n_ranges = 0;
  int run_of[18];
  int64_t first[18], last[18];

  Stencil(const Grid& g, int64_t key) {
    const int64_t b = key / g.n_cells, cell = key % g.n_cells;
    const int64_t c0 = cell % g.dims[0], c1 = (cell / g.stride1) % g.dims[1], c2 = cell / g.stride2;
    const int n_runs = g.dim == 3 ? 9 : 3;
    for (int r = 0; r < n_runs; ++r) {
      int64_t y = c1 + r % 3 - 1, z = g.dim == 3 ? c2 + r / 3 - 1 : 0;
      if (g.period[1] > 0) y = (y + g.dims[1]) % g.dims[1];
      if (g.dim == 3 && g.period[2] > 0) z = (z + g.dims[2]) % g.dims[2];
      const int64_t base = y * g.stride1 + z * g.stride2 + b * g.n_cells;
      if (g.period[0] > 0) {
        add(r, base + std::max<int64_t>(c0 - 1, 0), base + std::min(c0 + 1, g.dims[0] - 1));
        if (c0 == 0) add(r, base + g.dims[0] - 1, base + g.dims[0] - 1);
        if (c0 == g.dims[0] - 1) add(r, base, base);
      } else {
        add(r, base + c0 - 1, base + c0 + 1);
      }
    }
  }
  void add(int r, int64_t f, int64_t l) {
    run_of[n_ranges] = r;
    first[n_ranges] = f;
    last[n_ranges++] = l;
  }
};

// Minimum image on one axis: the torch reference's two conditional shifts, in scalar_t.
// Open axes pass length = 0 and half = +inf: no shift.
template <typename scalar_t>
inline scalar_t wrap(scalar_t d, scalar_t length, scalar_t half) {
  for (int i = 0; i < 2; ++i) d = d > half ? d - length : (d < -half ? d + length : d);
  return d;
}

// The sources in key order, laid out for the scan: positions as structure of arrays (x, then
// y, then z; zeros in 2D) and the original indices, each padded with kPad entries so that a
// SIMD block may read past the end of a slice (the lanes beyond it are masked off).
constexpr int64_t kPad = 8;

template <typename scalar_t>
struct SortedSources {
  int64_t n = 0;
  const int64_t* keys = nullptr;  // (n,) sorted cell keys (inactive sources last)
  const int64_t* perm = nullptr;  // (n,) original index of each sorted source
  std::vector<scalar_t> soa;      // 3 * (n + kPad)
  std::vector<int32_t> id32;      // (n + kPad,) perm as int32 (check_source_count keeps n in range)
  std::vector<int64_t> cell_start;  // dense grids: first sorted source of each key; else empty

  // coord(i, a): axis a of sorted source i.
  template <typename Coord>
  SortedSources(const int64_t* keys_, const int64_t* perm_, int64_t n_, int dim, int64_t total_cells,
                const Coord& coord)
      : n(n_), keys(keys_), perm(perm_), soa(3 * (n_ + kPad), scalar_t(0)), id32(n_ + kPad, 0) {
    const int64_t stride = n + kPad;
    torchsph_threads::parallel_chunks(n, 4096, [&](int64_t, int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        for (int a = 0; a < dim; ++a) soa[a * stride + i] = coord(i, a);
        id32[i] = static_cast<int32_t>(perm[i]);
      }
    });
    // Dense grids get a table of cell starts (O(1) slice lookups); keys at or beyond
    // total_cells (inactive, or scenes the queries do not have) are never looked up.
    if (total_cells <= 8 * n + (int64_t(1) << 22)) {
      cell_start.resize(total_cells + 1);
      int64_t c = 0, i = 0;
      for (; i < n && keys[i] < total_cells; ++i)
        while (c <= keys[i]) cell_start[c++] = i;
      while (c <= total_cells) cell_start[c++] = i;
    }
  }
  const scalar_t* axis(int a) const { return soa.data() + a * (n + kPad); }
  // Sorted sources with keys in [first, last].
  int64_t begin(int64_t first) const {
    return cell_start.empty() ? std::lower_bound(keys, keys + n, first) - keys : cell_start[first];
  }
  int64_t end(int64_t last) const {
    return cell_start.empty() ? std::upper_bound(keys, keys + n, last) - keys : cell_start[last + 1];
  }
};

// One query's scan: its position and the periodic box (length 0 and half +inf on open axes).
template <typename scalar_t>
struct Probe {
  scalar_t x[3], r2, length[3], half[3];
};

// Appends to `found` the original indices of the sources ids[0, len) (positions px, py, pz)
// within the radius; returns the new count. Squared distances round as the torch reference:
// separate multiplies and adds, ((d0^2 + d1^2) + d2^2), compared with `<` (NaN: never).
// The generic version computes the distances (a loop the compiler vectorises), then
// compacts without branches; `found` needs room for n + len.
template <bool periodic, typename scalar_t, typename index_t>
inline int64_t within_radius_scalar(const scalar_t* __restrict__ px, const scalar_t* __restrict__ py,
                                    const scalar_t* __restrict__ pz, const index_t* ids, int64_t len,
                                    const Probe<scalar_t>& p, index_t* found, int64_t n, scalar_t* dist2) {
  for (int64_t j = 0; j < len; ++j) {
    scalar_t d0 = p.x[0] - px[j], d1 = p.x[1] - py[j], d2 = p.x[2] - pz[j];
    if (periodic) {
      d0 = wrap(d0, p.length[0], p.half[0]);
      d1 = wrap(d1, p.length[1], p.half[1]);
      d2 = wrap(d2, p.length[2], p.half[2]);
    }
    dist2[j] = (d0 * d0 + d1 * d1) + d2 * d2;
  }
  for (int64_t j = 0; j < len; ++j) {
    found[n] = ids[j];
    n += dist2[j] < p.r2;
  }
  return n;
}
// The SIMD builds specialise this for float with int32 indices.
template <bool periodic, typename scalar_t, typename index_t>
inline int64_t within_radius(const scalar_t* px, const scalar_t* py, const scalar_t* pz, const index_t* ids,
                             int64_t len, const Probe<scalar_t>& p, index_t* found, int64_t n, scalar_t* dist2) {
  return within_radius_scalar<periodic>(px, py, pz, ids, len, p, found, n, dist2);
}

// The first `capacity` of `n` ascending indices into `row`, then the sentinel.
template <typename index_t>
inline void copy_row(const index_t* sorted, int64_t n, int32_t* row, int64_t capacity, int64_t sentinel) {
  const int64_t k = std::min(n, capacity);
  for (int64_t a = 0; a < k; ++a) row[a] = static_cast<int32_t>(sorted[a]);
  std::fill(row + k, row + capacity, static_cast<int32_t>(sentinel));
}

// Writes the `n` indices in `found` into `row` (capacity entries) ascending, the first
// `capacity` of them, then the sentinel. The generic version: insertion sort (the lists
// are short), in place.
template <typename index_t>
inline void write_sorted_row(index_t* found, int64_t n, int32_t* row, int64_t capacity, int64_t sentinel) {
  for (int64_t a = 1; a < n; ++a) {
    const index_t v = found[a];
    int64_t b = a;
    for (; b > 0 && found[b - 1] > v; --b) found[b] = found[b - 1];
    found[b] = v;
  }
  copy_row(found, n, row, capacity, sentinel);
}

#if defined(__AVX2__)
// For each 8-bit lane mask, the set lanes in order (then zeros): a permutation that packs
// the selected lanes of a vector to its front.
struct PackTable {
  alignas(32) int32_t lanes[256][8];
  PackTable() {
    for (int m = 0; m < 256; ++m) {
      int k = 0;
      for (int b = 0; b < 8; ++b)
        if (m >> b & 1) lanes[m][k++] = b;
      while (k < 8) lanes[m][k++] = 0;
    }
  }
};
const PackTable kPack;

// One axis of minimum image, 8 lanes: exactly the scalar wrap() (the two tests exclude
// each other, NaN passes unchanged).
inline __m256 wrap8(__m256 d, __m256 length, __m256 half) {
  const __m256 minus_half = _mm256_sub_ps(_mm256_setzero_ps(), half);
  for (int i = 0; i < 2; ++i) {
    const __m256 above = _mm256_cmp_ps(d, half, _CMP_GT_OQ), below = _mm256_cmp_ps(d, minus_half, _CMP_LT_OQ);
    d = _mm256_blendv_ps(_mm256_blendv_ps(d, _mm256_sub_ps(d, length), above), _mm256_add_ps(d, length), below);
  }
  return d;
}

// float, int32 indices: 8 candidates at a time, the slice's tail masked off (the arrays are
// padded), the hits packed by a permutation: no branch on the data. `found` needs room for
// n + len + 8.
template <bool periodic>
inline int64_t within_radius_avx2(const float* px, const float* py, const float* pz, const int32_t* ids, int64_t len,
                                  const Probe<float>& p, int32_t* found, int64_t n) {
  const __m256 x0 = _mm256_set1_ps(p.x[0]), x1 = _mm256_set1_ps(p.x[1]), x2 = _mm256_set1_ps(p.x[2]);
  const __m256 r2 = _mm256_set1_ps(p.r2);
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  for (int64_t j = 0; j < len; j += 8) {
    __m256 d0 = _mm256_sub_ps(x0, _mm256_loadu_ps(px + j)), d1 = _mm256_sub_ps(x1, _mm256_loadu_ps(py + j));
    __m256 d2 = _mm256_sub_ps(x2, _mm256_loadu_ps(pz + j));
    if (periodic) {
      d0 = wrap8(d0, _mm256_set1_ps(p.length[0]), _mm256_set1_ps(p.half[0]));
      d1 = wrap8(d1, _mm256_set1_ps(p.length[1]), _mm256_set1_ps(p.half[1]));
      d2 = wrap8(d2, _mm256_set1_ps(p.length[2]), _mm256_set1_ps(p.half[2]));
    }
    const __m256 s2 = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(d0, d0), _mm256_mul_ps(d1, d1)), _mm256_mul_ps(d2, d2));
    const __m256i in_slice = _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int32_t>(std::min<int64_t>(len - j, 8))), lane);
    const __m256 hit = _mm256_and_ps(_mm256_cmp_ps(s2, r2, _CMP_LT_OQ), _mm256_castsi256_ps(in_slice));
    const int mask = _mm256_movemask_ps(hit);
    const __m256i packed = _mm256_permutevar8x32_epi32(
        _mm256_loadu_si256(reinterpret_cast<const __m256i*>(ids + j)),
        _mm256_load_si256(reinterpret_cast<const __m256i*>(kPack.lanes[mask])));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(found + n), packed);
    n += _mm_popcnt_u32(static_cast<unsigned>(mask));
  }
  return n;
}

template <>
inline int64_t within_radius<false, float, int32_t>(const float* px, const float* py, const float* pz,
                                                    const int32_t* ids, int64_t len, const Probe<float>& p,
                                                    int32_t* found, int64_t n, float*) {
  return within_radius_avx2<false>(px, py, pz, ids, len, p, found, n);
}
template <>
inline int64_t within_radius<true, float, int32_t>(const float* px, const float* py, const float* pz,
                                                   const int32_t* ids, int64_t len, const Probe<float>& p,
                                                   int32_t* found, int64_t n, float*) {
  return within_radius_avx2<true>(px, py, pz, ids, len, p, found, n);
}

// int32: rank sort, no branch on the data. The rank of an index is how many of the others
// are smaller (the indices are distinct), counted 8 ranks at a time against each index in
// turn; each index is then stored at its rank, if below capacity. O(n^2 / 8): insertion sort
// above 256. `found` needs room for n rounded up to 8.
template <>
inline void write_sorted_row<int32_t>(int32_t* found, int64_t n, int32_t* row, int64_t capacity, int64_t sentinel) {
  if (n > 256) {
    std::sort(found, found + n);
    return copy_row(found, n, row, capacity, sentinel);
  }
  alignas(32) int32_t rank[256];
  const int64_t n8 = (n + 7) & ~int64_t(7);
  for (int64_t a = n; a < n8; ++a) found[a] = std::numeric_limits<int32_t>::max();
  for (int64_t a = 0; a < n8; a += 8) {
    const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(found + a));
    __m256i r0 = _mm256_setzero_si256(), r1 = _mm256_setzero_si256();  // two chains
    int64_t b = 0;
    for (; b + 1 < n; b += 2) {
      r0 = _mm256_sub_epi32(r0, _mm256_cmpgt_epi32(v, _mm256_set1_epi32(found[b])));
      r1 = _mm256_sub_epi32(r1, _mm256_cmpgt_epi32(v, _mm256_set1_epi32(found[b + 1])));
    }
    if (b < n) r0 = _mm256_sub_epi32(r0, _mm256_cmpgt_epi32(v, _mm256_set1_epi32(found[b])));
    _mm256_store_si256(reinterpret_cast<__m256i*>(rank + a), _mm256_add_epi32(r0, r1));
  }
  for (int64_t a = 0; a < n; ++a)
    if (rank[a] < capacity) row[rank[a]] = found[a];
  std::fill(row + std::min(n, capacity), row + capacity, static_cast<int32_t>(sentinel));
}
#elif defined(__SSE2__)
// float without AVX2: 4 candidates at a time, compare and mask (SSE2), then the scalar
// loop for the slice's remainder.
template <>
inline int64_t within_radius<false, float, int32_t>(const float* px, const float* py, const float* pz,
                                                    const int32_t* ids, int64_t len, const Probe<float>& p,
                                                    int32_t* found, int64_t n, float* dist2) {
  int64_t j = 0;
  const __m128 x0 = _mm_set1_ps(p.x[0]), x1 = _mm_set1_ps(p.x[1]), x2 = _mm_set1_ps(p.x[2]);
  const __m128 r2 = _mm_set1_ps(p.r2);
  for (; j + 4 <= len; j += 4) {
    const __m128 d0 = _mm_sub_ps(x0, _mm_loadu_ps(px + j)), d1 = _mm_sub_ps(x1, _mm_loadu_ps(py + j));
    const __m128 d2 = _mm_sub_ps(x2, _mm_loadu_ps(pz + j));
    const __m128 s2 = _mm_add_ps(_mm_add_ps(_mm_mul_ps(d0, d0), _mm_mul_ps(d1, d1)), _mm_mul_ps(d2, d2));
    for (int mask = _mm_movemask_ps(_mm_cmplt_ps(s2, r2)); mask; mask &= mask - 1)
      found[n++] = ids[j + __builtin_ctz(mask)];
  }
  return within_radius_scalar<false>(px + j, py + j, pz + j, ids + j, len - j, p, found, n, dist2);
}
#endif

// Query points against the sorted sources. `qkeys` are the query keys; `qorder` the queries
// in key order. `self`: the queries are the sources in the same order (qorder == perm), so
// their positions are read from the sorted arrays, sequentially. Writes full rows of `out`
// and `cnt`; returns {max run, max count}.
//
// Queries are processed in cell order, each thread a range of whole cells: the stencil's
// slices are looked up once per cell and every query of the cell scans them in place.
template <typename scalar_t, typename index_t>
std::pair<int64_t, int64_t> query_sorted(const Grid& g, const scalar_t* q, const std::vector<int64_t>& qkeys,
                                         const std::vector<int64_t>& qorder, const SortedSources<scalar_t>& src,
                                         const index_t* ids, double radius, int64_t capacity, int32_t* out,
                                         int32_t* cnt, bool self) {
  const int dim = g.dim;
  const scalar_t *sx = src.axis(0), *sy = src.axis(1), *sz = src.axis(2);
  const int64_t nq = static_cast<int64_t>(qorder.size()), ns = src.n;
  Probe<scalar_t> probe;
  // radius^2 in double, then rounded once: what torch does with `d2 < radius * radius`.
  probe.r2 = static_cast<scalar_t>(radius * radius);
  for (int a = 0; a < 3; ++a) {
    probe.length[a] = static_cast<scalar_t>(g.period[a]);
    probe.half[a] =
        g.period[a] > 0 ? static_cast<scalar_t>(0.5 * g.period[a]) : std::numeric_limits<scalar_t>::infinity();
  }
  const bool periodic = g.period[0] > 0 || g.period[1] > 0 || (dim == 3 && g.period[2] > 0);
  const int n_runs = dim == 3 ? 9 : 3;
  const int64_t n_threads = at::get_num_threads() + 1;
  std::vector<int64_t> max_run(n_threads, 0), max_count(n_threads, 0);
  std::vector<int64_t> qk(nq);  // query keys in query order: cells are runs of equal keys
  torchsph_threads::parallel_chunks(nq, 4096, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) qk[p] = qkeys[qorder[p]];
  });
  torchsph_threads::parallel_chunks(nq, 1024, [&](int64_t t, int64_t begin, int64_t end) {
    // Move both ends forward to cell boundaries, so that each cell is one thread's.
    auto align = [&](int64_t p) {
      if (p == 0) return p;
      while (p < nq && qk[p] == qk[p - 1]) ++p;
      return p;
    };
    begin = align(begin);
    end = align(end);
    std::vector<index_t> found;
    std::vector<scalar_t> dist2;
    Probe<scalar_t> pr = probe;
    int64_t local_run = 0, local_count = 0;
    for (int64_t p = begin; p < end;) {
      const int64_t key = qk[p];
      int64_t p_end = p + 1;
      while (p_end < end && qk[p_end] == key) ++p_end;
      if (key == kInactiveKey) {  // inactive queries sort last: no neighbours
        for (; p < p_end; ++p) {
          const int64_t i = qorder[p];
          cnt[i] = 0;
          std::fill(out + i * capacity, out + (i + 1) * capacity, static_cast<int32_t>(ns));
        }
        continue;
      }
      // The slices [f, l) of sorted sources in this cell's stencil.
      const Stencil st(g, key);
      int64_t run_len[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, f[18], l[18], longest = 0, total = 0;
      for (int r = 0; r < st.n_ranges; ++r) {
        f[r] = src.begin(st.first[r]);
        l[r] = std::max(f[r], src.end(st.last[r]));
        run_len[st.run_of[r]] += l[r] - f[r];
        longest = std::max(longest, l[r] - f[r]);
        total += l[r] - f[r];
      }
      for (int r = 0; r < n_runs; ++r) local_run = std::max(local_run, run_len[r]);
      found.resize(total + 2 * kPad);
      dist2.resize(longest);
      for (; p < p_end; ++p) {
        const int64_t i = qorder[p];
        pr.x[0] = self ? sx[p] : q[i * dim];
        pr.x[1] = self ? sy[p] : q[i * dim + 1];
        pr.x[2] = self ? sz[p] : (dim == 3 ? q[i * dim + 2] : scalar_t(0));
        // In 2D the z terms are 0 - 0: adding +0 leaves each sum unchanged.
        int64_t n = 0;
        for (int r = 0; r < st.n_ranges; ++r) {
          const int64_t a = f[r], len = l[r] - f[r];
          n = periodic ? within_radius<true>(sx + a, sy + a, sz + a, ids + a, len, pr, found.data(), n, dist2.data())
                       : within_radius<false>(sx + a, sy + a, sz + a, ids + a, len, pr, found.data(), n, dist2.data());
        }
        cnt[i] = static_cast<int32_t>(n);
        local_count = std::max(local_count, n);
        write_sorted_row(found.data(), n, out + i * capacity, capacity, ns);
      }
    }
    max_run[t] = local_run;
    max_count[t] = local_count;
  });
  return {*std::max_element(max_run.begin(), max_run.end()) * n_runs,
          *std::max_element(max_count.begin(), max_count.end())};
}

const int64_t* opt_i64(const torch::Tensor& t) {
  return t.defined() && t.numel() > 0 ? t.data_ptr<int64_t>() : nullptr;
}
const bool* opt_bool(const torch::Tensor& t) { return t.defined() && t.numel() > 0 ? t.data_ptr<bool>() : nullptr; }

// Memory of large index tables, reused: a table's buffer goes back here when its tensor is
// freed, and the next table of the same size takes it, already mapped. A simulation keeps the
// previous step's table alive while it builds the next, so fresh memory is handed out each
// step, and first touching a 23 MB table (44,649 x 64) page-faults ~5,600 times: 3-4 ms of
// an 11 ms call on the 2-core machine. At most kMaxBuffers buffers and kMaxBytes are kept.
class BufferPool {
 public:
  static constexpr size_t kMinBytes = size_t(1) << 20, kMaxBuffers = 4, kMaxBytes = size_t(1) << 30;

  void* take(size_t bytes) {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      for (size_t i = 0; i < free_.size(); ++i)
        if (free_[i].first == bytes) {
          void* p = free_[i].second;
          free_.erase(free_.begin() + i);
          cached_ -= bytes;
          return p;
        }
    }
    void* p = nullptr;
    TORCH_CHECK(posix_memalign(&p, 64, bytes) == 0, "neighbors_cpu: out of memory for a ", bytes, "-byte table");
    return p;
  }
  void give(void* p, size_t bytes) {
    std::lock_guard<std::mutex> lock(mutex_);
    if (free_.size() == kMaxBuffers || cached_ + bytes > kMaxBytes) {  // drop the oldest
      if (free_.empty()) return std::free(p);
      cached_ -= free_.front().first;
      std::free(free_.front().second);
      free_.erase(free_.begin());
    }
    free_.emplace_back(bytes, p);
    cached_ += bytes;
  }

 private:
  std::mutex mutex_;
  std::vector<std::pair<size_t, void*>> free_;
  size_t cached_ = 0;
};

BufferPool& buffer_pool() {
  static BufferPool* pool = new BufferPool;  // never destroyed: tensors may be freed at exit
  return *pool;
}

torch::Tensor index_table(int64_t nq, int64_t capacity) {
  const size_t bytes = static_cast<size_t>(nq) * static_cast<size_t>(capacity) * sizeof(int32_t);
  if (bytes < BufferPool::kMinBytes) return torch::empty({nq, capacity}, torch::kInt32);
  void* p = buffer_pool().take(bytes);
  return torch::from_blob(
      p, {nq, capacity}, [bytes](void* q) { buffer_pool().give(q, bytes); }, torch::kInt32);
}

// (index, count, max_candidates, overflow). Index and count are left uninitialised: the
// query writes every row (filling them here would start a torch parallel op, see the top).
std::vector<torch::Tensor> outputs(int64_t nq, int64_t capacity) {
  return {index_table(nq, capacity), torch::empty({nq}, torch::kInt32), torch::zeros({}, torch::kInt64),
          torch::zeros({}, torch::kBool)};
}

// The result with no neighbours at all: sentinel rows, zero counts.
void no_neighbors(std::vector<torch::Tensor>& res, int64_t ns) {
  res[0].fill_(ns);
  res[1].zero_();
}

// Query keys and order, then query_sorted; fills `res` (index, count, max_cand, overflow).
template <typename scalar_t>
void run_queries(const Grid& g, const torch::Tensor& query, const int64_t* qb, const bool* qa,
                 const SortedSources<scalar_t>& src, double radius, int64_t capacity, int64_t total_cells,
                 std::vector<torch::Tensor>& res, const std::vector<int64_t>* shared_keys,
                 const std::vector<int64_t>* shared_order) {
  const scalar_t* q = query.data_ptr<scalar_t>();
  const int64_t nq = query.size(0);
  std::vector<int64_t> own_keys, own_order;
  if (!shared_keys) {
    own_keys = point_keys(g, q, nq, qb, qa);
    own_order = order_by_key(own_keys, total_cells);
  }
  const auto& qkeys = shared_keys ? *shared_keys : own_keys;
  const auto& qorder = shared_order ? *shared_order : own_order;
  int32_t* index = res[0].data_ptr<int32_t>();
  int32_t* count = res[1].data_ptr<int32_t>();
  const bool self = shared_order != nullptr;
  // 32-bit source ids: twice the lanes per SIMD block, and what the table stores.
  const auto mc = query_sorted(g, q, qkeys, qorder, src, src.id32.data(), radius, capacity, index, count, self);
  res[2].fill_(mc.first);
  res[3].fill_(res[3].item<bool>() || mc.second > capacity);
}

template <typename scalar_t>
bool finite_active(const scalar_t* x, int64_t n, int dim, const bool* act) {
  for (int64_t i = 0; i < n; ++i)
    if (!act || act[i])
      for (int a = 0; a < dim; ++a)
        if (!std::isfinite(x[i * dim + a])) return false;
  return true;
}

template <typename scalar_t>
std::vector<torch::Tensor> neighbors_impl(const torch::Tensor& query, const torch::Tensor& source, double radius,
                                          int64_t capacity, const torch::Tensor& query_batch,
                                          const torch::Tensor& source_batch, const torch::Tensor& query_active,
                                          const torch::Tensor& source_active, const std::vector<double>& plo,
                                          const std::vector<double>& plen) {
  const int64_t nq = query.size(0), ns = source.size(0);
  const int dim = static_cast<int>(query.size(1));
  auto res = outputs(nq, capacity);
  if (nq == 0 || ns == 0) {
    no_neighbors(res, ns);
    return res;
  }
  const scalar_t* q = query.data_ptr<scalar_t>();
  const scalar_t* s = source.data_ptr<scalar_t>();
  const int64_t* qb = opt_i64(query_batch);
  const int64_t* sb = opt_i64(source_batch);
  const bool* qa = opt_bool(query_active);
  const bool* sa = opt_bool(source_active);

  // Grid bounds over active points (float64), one cell of margin on each side (open axes).
  double lo[3], hi[3];
  for (int a = 0; a < dim; ++a) lo[a] = std::numeric_limits<double>::infinity(), hi[a] = -lo[a];
  auto extend = [&](const scalar_t* x, int64_t n, const bool* act) {
    for (int64_t i = 0; i < n; ++i) {
      if (act && !act[i]) continue;
      for (int a = 0; a < dim; ++a) {
        const double v = static_cast<double>(x[i * dim + a]);
        lo[a] = std::min(lo[a], v);  // NaN never wins a comparison: checked below
        hi[a] = std::max(hi[a], v);
      }
    }
  };
  extend(q, nq, qa);
  extend(s, ns, sa);
  bool ok = finite_active(q, nq, dim, qa) && finite_active(s, ns, dim, sa);
  Grid g;
  g.dim = dim;
  double n_cells_d = 1.0;
  for (int a = 0; a < dim; ++a) {
    if (plen[a] > 0) {
      const double n = std::floor(plen[a] / radius);
      g.lo[a] = plo[a], g.cell[a] = plen[a] / n, g.period[a] = plen[a], g.dims[a] = static_cast<int64_t>(n);
      n_cells_d *= n;
      continue;
    }
    const double l = std::isfinite(lo[a]) ? lo[a] : 0.0, h = std::isfinite(hi[a]) ? hi[a] : 0.0;
    g.lo[a] = l - radius;
    g.cell[a] = radius;
    const double n = std::max(std::floor((h - g.lo[a]) / radius) + 2.0, 3.0);
    n_cells_d *= n;
    g.dims[a] = n < 4.0e18 ? static_cast<int64_t>(n) : static_cast<int64_t>(4.0e18);
  }
  int64_t n_batches = 1;
  if (qb) {
    for (int64_t i = 0; i < ns; ++i) n_batches = std::max(n_batches, sb[i] + 1);
    for (int64_t i = 0; i < nq; ++i) n_batches = std::max(n_batches, qb[i] + 1);
  }
  if (!ok || n_cells_d * static_cast<double>(n_batches) > 4.611686018427388e18) {
    no_neighbors(res, ns);
    res[3].fill_(true);
    return res;
  }
  g.finish();
  const int64_t total_cells = g.n_cells * n_batches;

  const std::vector<int64_t> skey = point_keys(g, s, ns, sb, sa);
  const std::vector<int64_t> perm = order_by_key(skey, total_cells);
  std::vector<int64_t> sorted_key(ns);
  torchsph_threads::parallel_chunks(ns, 4096, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) sorted_key[i] = skey[perm[i]];
  });
  const SortedSources<scalar_t> src(sorted_key.data(), perm.data(), ns, dim, total_cells,
                                    [&](int64_t i, int a) { return s[perm[i] * dim + a]; });
  // Self search (the same points, masks and scene ids): the source order is the query order.
  const bool same = q == s && nq == ns && qb == sb && qa == sa;
  run_queries<scalar_t>(g, query, qb, qa, src, radius, capacity, total_cells, res, same ? &skey : nullptr,
                        same ? &perm : nullptr);
  return res;
}

template <typename scalar_t>
std::vector<torch::Tensor> in_table_impl(const torch::Tensor& query, const torch::Tensor& sorted_keys,
                                         const torch::Tensor& perm, const torch::Tensor& sorted_pos,
                                         const torch::Tensor& grid, double radius, int64_t capacity,
                                         const torch::Tensor& query_batch, const torch::Tensor& query_active,
                                         const std::vector<double>& plen) {
  const int64_t nq = query.size(0), ns = perm.size(0);
  const int dim = static_cast<int>(query.size(1));
  auto res = outputs(nq, capacity);
  if (nq == 0 || ns == 0) {
    no_neighbors(res, ns);
    return res;
  }
  Grid g;
  g.dim = dim;
  const double* gr = grid.data_ptr<double>();
  for (int a = 0; a < dim; ++a) {
    g.lo[a] = gr[a], g.cell[a] = gr[dim + a], g.dims[a] = static_cast<int64_t>(gr[2 * dim + a]);
    g.period[a] = plen[a];
  }
  g.finish();
  const int64_t* qb = opt_i64(query_batch);
  const bool* qa = opt_bool(query_active);
  const scalar_t* q = query.data_ptr<scalar_t>();
  res[3].fill_(!finite_active(q, nq, dim, qa));
  int64_t n_batches = 1;
  if (qb)
    for (int64_t i = 0; i < nq; ++i) n_batches = std::max(n_batches, qb[i] + 1);
  const scalar_t* sp = sorted_pos.data_ptr<scalar_t>();
  const SortedSources<scalar_t> src(sorted_keys.data_ptr<int64_t>(), perm.data_ptr<int64_t>(), ns, dim,
                                    g.n_cells * n_batches, [&](int64_t i, int a) { return sp[i * dim + a]; });
  run_queries<scalar_t>(g, query, qb, qa, src, radius, capacity, g.n_cells * n_batches, res, nullptr, nullptr);
  return res;
}

void check_points(const torch::Tensor& query, int64_t dim_expected, const char* name) {
  TORCH_CHECK(query.device().is_cpu(), name, ": tensors must be on the CPU");
  TORCH_CHECK(query.dim() == 2 && (query.size(1) == 2 || query.size(1) == 3), name,
              ": points must be (N, 2) or (N, 3)");
  TORCH_CHECK(dim_expected < 0 || query.size(1) == dim_expected, name, ": points must all have the same dim");
}

// The table holds int32 indices (half the memory of int64, read by every pair sum), with the
// source count as the sentinel.
void check_source_count(int64_t ns, const char* name) {
  TORCH_CHECK(ns < std::numeric_limits<int32_t>::max() - kPad, name, ": at most ",
              std::numeric_limits<int32_t>::max() - kPad - 1, " sources (int32 neighbour indices), got ", ns);
}

torch::Tensor contig(const torch::Tensor& t) { return t.defined() ? t.contiguous() : t; }

}  // namespace

std::vector<torch::Tensor> neighbors_cpu(torch::Tensor query, torch::Tensor source, double radius, int64_t capacity,
                                         torch::Tensor query_batch, torch::Tensor source_batch,
                                         torch::Tensor query_active, torch::Tensor source_active,
                                         std::vector<double> periodic_lo, std::vector<double> periodic_length) {
  check_points(query, -1, "neighbors_cpu");
  check_points(source, query.size(1), "neighbors_cpu");
  check_source_count(source.size(0), "neighbors_cpu");
  TORCH_CHECK(query.scalar_type() == source.scalar_type(), "query and source must have the same dtype");
  TORCH_CHECK(static_cast<int64_t>(periodic_lo.size()) == query.size(1) &&
                  static_cast<int64_t>(periodic_length.size()) == query.size(1),
              "periodic_lo and periodic_length must have dim entries");
  // contiguous() keeps the data of contiguous inputs: the self-search shortcut relies on it.
  query = query.contiguous();
  source = source.contiguous();
  std::vector<torch::Tensor> result;
  AT_DISPATCH_FLOATING_TYPES(query.scalar_type(), "neighbors_cpu", [&] {
    result = neighbors_impl<scalar_t>(query, source, radius, capacity, contig(query_batch), contig(source_batch),
                                      contig(query_active), contig(source_active), periodic_lo, periodic_length);
  });
  return result;
}

std::vector<torch::Tensor> neighbors_in_table_cpu(torch::Tensor query, torch::Tensor sorted_keys, torch::Tensor perm,
                                                  torch::Tensor sorted_pos, torch::Tensor grid, double radius,
                                                  int64_t capacity, torch::Tensor query_batch,
                                                  torch::Tensor query_active, std::vector<double> periodic_length) {
  check_points(query, -1, "neighbors_in_table_cpu");
  check_points(sorted_pos, query.size(1), "neighbors_in_table_cpu");
  check_source_count(sorted_pos.size(0), "neighbors_in_table_cpu");
  TORCH_CHECK(query.scalar_type() == sorted_pos.scalar_type(), "query and table positions must have the same dtype");
  TORCH_CHECK(grid.scalar_type() == torch::kFloat64 && grid.dim() == 2 && grid.size(0) == 3 &&
                  grid.size(1) == query.size(1),
              "grid must be (3, dim) float64");
  TORCH_CHECK(static_cast<int64_t>(periodic_length.size()) == query.size(1), "periodic_length must have dim entries");
  query = query.contiguous();
  std::vector<torch::Tensor> result;
  AT_DISPATCH_FLOATING_TYPES(query.scalar_type(), "neighbors_in_table_cpu", [&] {
    result = in_table_impl<scalar_t>(query, sorted_keys.contiguous(), perm.contiguous(), sorted_pos.contiguous(),
                                     grid.contiguous(), radius, capacity, contig(query_batch), contig(query_active),
                                     periodic_length);
  });
  return result;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("neighbors_cpu", &neighbors_cpu, "fixed-capacity neighbour table");
  m.def("neighbors_in_table_cpu", &neighbors_in_table_cpu, "fixed-capacity neighbour table, prebuilt sources");
  m.def(
      "threads", [] { return torchsph_threads::uses_torch_openmp() ? "torch-openmp" : "std-thread"; },
      "what the kernels' parallel loops run on (common/parallel.h)");
}

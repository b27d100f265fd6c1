// Fixed-capacity neighbour tables on the CPU, same contract as the pure-torch reference
// (torchsph.neighbors): sources hashed into cells (size `radius` on open axes, L / n on
// periodic axes), sorted by cell key, and for each query the 3^(dim-1) runs of three
// x-adjacent cells are scanned; pairs with |x_q - x_s| < radius (minimum image on periodic
// axes) are kept, sorted ascending per query, padded with the sentinel Ns. `count` is the
// true count (may exceed K).
//
// Speed: queries are processed in cell order, one cell at a time, each thread a range of
// whole cells: the stencil's key ranges are looked up once per cell and every query of the
// cell scans the sorted sources' structure-of-arrays slices in place (no sqrt; SSE compare
// and mask for float), insertion-sorts its short list and appends it to its thread's
// buffer; the rows are then written in index order (see query_sorted).
//
// Parallel loops run on short-lived std::threads, as many as torch.get_num_threads().
// Not OpenMP: at::parallel_for's OpenMP pragma lives in a header, so it would need
// -fopenmp and a second OpenMP runtime beside torch's bundled one, whose idle threads
// spin-wait and slow the torch ops of the rest of the step down.
#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <thread>
#include <vector>
#if defined(__SSE2__)
#include <emmintrin.h>
#endif

namespace {

constexpr int64_t kInactiveKey = std::numeric_limits<int64_t>::max();

// Split [0, n) into contiguous chunks of at least `grain`, one per thread; fn(t, begin, end).
template <typename F>
int64_t parallel_chunks(int64_t n, int64_t grain, const F& fn) {
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (n + grain - 1) / grain));
  const int64_t chunk = (n + threads - 1) / threads;
  std::vector<std::thread> pool;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t b = std::min(n, t * chunk), e = std::min(n, b + chunk);
    pool.emplace_back([&fn, t, b, e] { fn(t, b, e); });
  }
  fn(0, 0, std::min(n, chunk));
  for (auto& th : pool) th.join();
  return threads;
}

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
  parallel_chunks(n, 4096, [&](int64_t, int64_t begin, int64_t end) {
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

// Candidates within the radius, appended to `found` (count in n), as many as the SIMD path
// covers; returns where the scalar loop continues. Rounds exactly as the scalar loop:
// separate multiplies and adds, ((d0^2 + d1^2) + d2^2).
template <typename scalar_t>
inline int64_t within_simd(const scalar_t*, const scalar_t*, const scalar_t*, const int64_t*, int64_t, scalar_t,
                           scalar_t, scalar_t, scalar_t, int64_t*, int64_t&) {
  return 0;
}
#if defined(__SSE2__)
template <>
inline int64_t within_simd<float>(const float* px, const float* py, const float* pz, const int64_t* pid, int64_t m,
                                  float x0, float x1, float x2, float r2, int64_t* found, int64_t& n) {
  const __m128 X0 = _mm_set1_ps(x0), X1 = _mm_set1_ps(x1), X2 = _mm_set1_ps(x2), R2 = _mm_set1_ps(r2);
  int64_t j = 0;
  for (; j + 4 <= m; j += 4) {
    const __m128 d0 = _mm_sub_ps(X0, _mm_loadu_ps(px + j)), d1 = _mm_sub_ps(X1, _mm_loadu_ps(py + j));
    const __m128 d2 = _mm_sub_ps(X2, _mm_loadu_ps(pz + j));
    const __m128 s2 = _mm_add_ps(_mm_add_ps(_mm_mul_ps(d0, d0), _mm_mul_ps(d1, d1)), _mm_mul_ps(d2, d2));
    for (int mask = _mm_movemask_ps(_mm_cmplt_ps(s2, R2)); mask; mask &= mask - 1)
      found[n++] = pid[j + __builtin_ctz(mask)];
  }
  return j;
}
#endif

// Query points against sources sorted by key. `qkeys` are the query keys; `qorder` the
// queries in key order. `self`: the queries are the sources in the same order (qorder ==
// perm), so their positions are read from the sorted arrays, sequentially. Writes full
// rows of `out` and `cnt`; returns {max run, max count}.
template <typename scalar_t>
std::pair<int64_t, int64_t> query_sorted(const Grid& g, const scalar_t* q, const std::vector<int64_t>& qkeys,
                                         const std::vector<int64_t>& qorder, const int64_t* skeys,
                                         const int64_t* perm, const scalar_t* spos, int64_t ns, double radius,
                                         int64_t capacity, int64_t* out, int64_t* cnt, bool self) {
  const int dim = g.dim;
  // spos: sorted source positions as structure of arrays, x then y then z (zeros in 2D).
  const scalar_t *sx = spos, *sy = spos + ns, *sz = spos + 2 * ns;
  const int64_t nq = static_cast<int64_t>(qorder.size());
  // radius^2 in double, then rounded once: what torch does with `d2 < radius * radius`.
  const scalar_t r2 = static_cast<scalar_t>(radius * radius);
  scalar_t length[3], half[3];
  for (int a = 0; a < 3; ++a) {
    length[a] = static_cast<scalar_t>(g.period[a]);
    half[a] = g.period[a] > 0 ? static_cast<scalar_t>(0.5 * g.period[a]) : std::numeric_limits<scalar_t>::infinity();
  }
  const bool periodic = g.period[0] > 0 || g.period[1] > 0 || (dim == 3 && g.period[2] > 0);
  const int n_runs = dim == 3 ? 9 : 3;
  const int64_t n_threads = at::get_num_threads() + 1;
  std::vector<int64_t> max_run(n_threads, 0), max_count(n_threads, 0);
  // Phase 1 (cell order) appends each query's first K neighbours to its thread's buffer;
  // phase 2 copies them into the rows in index order: sequential writes of the large
  // (Nq, K) output instead of scattered ones (180,000 points, K = 64, 1 thread: 228 -> 190 ms).
  std::vector<std::vector<int64_t>> bufs(n_threads);
  std::vector<int64_t> where(nq);
  std::vector<int32_t> owner(nq, 0);
  std::vector<int64_t> qk(nq);  // query keys in query order: cells are runs of equal keys
  parallel_chunks(nq, 4096, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t p = begin; p < end; ++p) qk[p] = qkeys[qorder[p]];
  });
  parallel_chunks(nq, 1024, [&](int64_t t, int64_t begin, int64_t end) {
    // Move both ends forward to cell boundaries, so that each cell is one thread's.
    auto align = [&](int64_t p) {
      if (p == 0) return p;
      while (p < nq && qk[p] == qk[p - 1]) ++p;
      return p;
    };
    begin = align(begin);
    end = align(end);
    std::vector<scalar_t> dist2;
    std::vector<int64_t> found;
    std::vector<int64_t>& buf = bufs[t];
    buf.reserve(static_cast<size_t>((end - begin) * std::min<int64_t>(capacity, 48)));
    int64_t local_run = 0, local_count = 0;
    for (int64_t p = begin; p < end;) {
      const int64_t key = qk[p];
      int64_t p_end = p + 1;
      while (p_end < end && qk[p_end] == key) ++p_end;
      if (key == kInactiveKey) {  // inactive queries sort last: no neighbours
        for (; p < p_end; ++p) cnt[qorder[p]] = 0;
        continue;
      }
      // Gather the candidates of this cell's stencil.
      const Stencil st(g, key);
      int64_t run_len[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, f[18], l[18], m = 0;
      for (int r = 0; r < st.n_ranges; ++r) {
        f[r] = std::lower_bound(skeys, skeys + ns, st.first[r]) - skeys;
        l[r] = std::upper_bound(skeys + f[r], skeys + ns, st.last[r]) - skeys;
        run_len[st.run_of[r]] += l[r] - f[r];
        m = std::max(m, l[r] - f[r]);
      }
      for (int r = 0; r < n_runs; ++r) local_run = std::max(local_run, run_len[r]);
      int64_t total = 0;
      for (int r = 0; r < st.n_ranges; ++r) total += l[r] - f[r];
      found.resize(total + 4);
      dist2.resize(m);
      scalar_t* __restrict__ pd = dist2.data();
      for (; p < p_end; ++p) {
        const int64_t i = qorder[p];
        const scalar_t x0 = self ? sx[p] : q[i * dim], x1 = self ? sy[p] : q[i * dim + 1];
        const scalar_t x2 = self ? sz[p] : (dim == 3 ? q[i * dim + 2] : scalar_t(0));
        int64_t n = 0;
        // The candidates are the sorted sources' slices [f, l): scanned in place (SoA).
        // float, open axes: SIMD compare and mask (within_simd); otherwise squared distances
        // first (a loop the compiler vectorises), then a branch-free compaction. In 2D the z
        // terms are 0 - 0: adding +0 leaves the sum unchanged.
        for (int r = 0; r < st.n_ranges; ++r) {
          const scalar_t* __restrict__ px = sx + f[r];
          const scalar_t* __restrict__ py = sy + f[r];
          const scalar_t* __restrict__ pz = sz + f[r];
          const int64_t* pid = perm + f[r];
          const int64_t len = l[r] - f[r];
          int64_t j0 = 0;
          if (!periodic) {
            j0 = within_simd(px, py, pz, pid, len, x0, x1, x2, r2, found.data(), n);
            for (int64_t j = j0; j < len; ++j) {
              const scalar_t d0 = x0 - px[j], d1 = x1 - py[j], d2 = x2 - pz[j];
              pd[j] = (d0 * d0 + d1 * d1) + d2 * d2;
            }
          } else {
            for (int64_t j = 0; j < len; ++j) {
              const scalar_t d0 = wrap(x0 - px[j], length[0], half[0]), d1 = wrap(x1 - py[j], length[1], half[1]);
              const scalar_t d2 = wrap(x2 - pz[j], length[2], half[2]);
              pd[j] = (d0 * d0 + d1 * d1) + d2 * d2;
            }
          }
          for (int64_t j = j0; j < len; ++j) {
            found[n] = pid[j];
            n += pd[j] < r2;
          }
        }
        // Sorted ascending: insertion sort (the lists are short and partly ordered).
        int64_t* fd = found.data();
        for (int64_t a = 1; a < n; ++a) {
          const int64_t v = fd[a];
          int64_t b = a;
          for (; b > 0 && fd[b - 1] > v; --b) fd[b] = fd[b - 1];
          fd[b] = v;
        }
        cnt[i] = n;
        local_count = std::max(local_count, n);
        where[i] = static_cast<int64_t>(buf.size());
        owner[i] = static_cast<int32_t>(t);
        buf.insert(buf.end(), fd, fd + std::min(n, capacity));
      }
    }
    max_run[t] = local_run;
    max_count[t] = local_count;
  });
  parallel_chunks(nq, 2048, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const int64_t k = std::min(cnt[i], capacity);
      int64_t* row = out + i * capacity;
      if (k > 0) std::copy(bufs[owner[i]].data() + where[i], bufs[owner[i]].data() + where[i] + k, row);
      std::fill(row + k, row + capacity, ns);
    }
  });
  return {*std::max_element(max_run.begin(), max_run.end()) * n_runs,
          *std::max_element(max_count.begin(), max_count.end())};
}

const int64_t* opt_i64(const torch::Tensor& t) {
  return t.defined() && t.numel() > 0 ? t.data_ptr<int64_t>() : nullptr;
}
const bool* opt_bool(const torch::Tensor& t) { return t.defined() && t.numel() > 0 ? t.data_ptr<bool>() : nullptr; }

std::vector<torch::Tensor> outputs(int64_t nq, int64_t capacity) {
  return {torch::empty({nq, capacity}, torch::kInt64), torch::zeros({nq}, torch::kInt64),
          torch::zeros({}, torch::kInt64), torch::zeros({}, torch::kBool)};
}

// Query keys and order, then query_sorted; fills `res` (index, count, max_cand, overflow).
template <typename scalar_t>
void run_queries(const Grid& g, const torch::Tensor& query, const int64_t* qb, const bool* qa, const int64_t* skeys,
                 const int64_t* perm, const scalar_t* spos, int64_t ns, double radius, int64_t capacity,
                 int64_t total_cells, std::vector<torch::Tensor>& res, const std::vector<int64_t>* shared_keys,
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
  auto mc = query_sorted<scalar_t>(g, q, qkeys, qorder, skeys, perm, spos, ns, radius, capacity,
                                   res[0].data_ptr<int64_t>(), res[1].data_ptr<int64_t>(), shared_order != nullptr);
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
    res[0].fill_(ns);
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
    res[0].fill_(ns);
    res[3].fill_(true);
    return res;
  }
  g.finish();
  const int64_t total_cells = g.n_cells * n_batches;

  const std::vector<int64_t> skey = point_keys(g, s, ns, sb, sa);
  const std::vector<int64_t> perm = order_by_key(skey, total_cells);
  std::vector<int64_t> sorted_key(ns);
  std::vector<scalar_t> sorted_pos(3 * ns, scalar_t(0));  // structure of arrays
  parallel_chunks(ns, 4096, [&](int64_t, int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      sorted_key[i] = skey[perm[i]];
      for (int a = 0; a < dim; ++a) sorted_pos[a * ns + i] = s[perm[i] * dim + a];
    }
  });
  // Self search (the same points, masks and scene ids): the source order is the query order.
  const bool same = q == s && nq == ns && qb == sb && qa == sa;
  run_queries<scalar_t>(g, query, qb, qa, sorted_key.data(), perm.data(), sorted_pos.data(), ns, radius, capacity,
                        total_cells, res, same ? &skey : nullptr, same ? &perm : nullptr);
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
    res[0].fill_(ns);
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
  std::vector<scalar_t> soa(3 * ns, scalar_t(0));
  const scalar_t* sp = sorted_pos.data_ptr<scalar_t>();
  for (int64_t i = 0; i < ns; ++i)
    for (int a = 0; a < dim; ++a) soa[a * ns + i] = sp[i * dim + a];
  run_queries<scalar_t>(g, query, qb, qa, sorted_keys.data_ptr<int64_t>(), perm.data_ptr<int64_t>(), soa.data(), ns,
                        radius, capacity, g.n_cells * n_batches, res, nullptr, nullptr);
  return res;
}

void check_points(const torch::Tensor& query, int64_t dim_expected, const char* name) {
  TORCH_CHECK(query.device().is_cpu(), name, ": tensors must be on the CPU");
  TORCH_CHECK(query.dim() == 2 && (query.size(1) == 2 || query.size(1) == 3), name,
              ": points must be (N, 2) or (N, 3)");
  TORCH_CHECK(dim_expected < 0 || query.size(1) == dim_expected, name, ": points must all have the same dim");
}

torch::Tensor contig(const torch::Tensor& t) { return t.defined() ? t.contiguous() : t; }

}  // namespace

std::vector<torch::Tensor> neighbors_cpu(torch::Tensor query, torch::Tensor source, double radius, int64_t capacity,
                                         torch::Tensor query_batch, torch::Tensor source_batch,
                                         torch::Tensor query_active, torch::Tensor source_active,
                                         std::vector<double> periodic_lo, std::vector<double> periodic_length) {
  check_points(query, -1, "neighbors_cpu");
  check_points(source, query.size(1), "neighbors_cpu");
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
}

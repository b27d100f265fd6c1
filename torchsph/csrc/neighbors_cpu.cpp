// Fixed-capacity neighbour tables on the CPU, same contract as
// torchsph.neighbors.neighbors_torch: sources hashed into cells of size `radius`,
// sorted by cell key, and for each query the 3^(dim-1) runs of three x-adjacent
// cells are scanned; pairs with |x_q - x_s| < radius are kept, sorted ascending
// per query, padded with the sentinel Ns. `count` is the true count (may exceed K).
// Parallel loops run on short-lived std::threads, as many as torch.get_num_threads().
// Not OpenMP: at::parallel_for's OpenMP pragma lives in a header, so it would need
// -fopenmp and a second OpenMP runtime beside torch's bundled one, whose idle threads
// spin-wait and slow the torch ops of the rest of the step down.
#include <ATen/Parallel.h>
#include <torch/extension.h>

#include <algorithm>
#include <atomic>
#include <thread>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>


namespace {

// Split [0, n) into contiguous chunks of at least `grain`, one per thread.
template <typename F>
void parallel_for(int64_t n, int64_t grain, const F& fn) {
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (n + grain - 1) / grain));
  if (threads <= 1) {
    fn(0, n);
    return;
  }
  std::vector<std::thread> pool;
  const int64_t chunk = (n + threads - 1) / threads;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t b = t * chunk, e = std::min(n, b + chunk);
    if (b < e) pool.emplace_back([&fn, b, e] { fn(b, e); });
  }
  fn(0, std::min(n, chunk));
  for (auto& th : pool) th.join();
}

template <typename scalar_t>
std::vector<torch::Tensor> neighbors_impl(const torch::Tensor& query, const torch::Tensor& source, double radius_d,
                                          int64_t capacity, const torch::Tensor& query_batch,
                                          const torch::Tensor& source_batch, const torch::Tensor& query_active,
                                          const torch::Tensor& source_active) {
  const int64_t nq = query.size(0), ns = source.size(0), dim = query.size(1);
  const scalar_t radius = static_cast<scalar_t>(radius_d);
  // radius^2 in double, then rounded once: what torch does with `d2 < radius * radius`.
  const scalar_t r2 = static_cast<scalar_t>(radius_d * radius_d);
  auto index = torch::full({nq, capacity}, ns, torch::kInt64);
  auto count = torch::zeros({nq}, torch::kInt64);
  auto max_cand = torch::zeros({}, torch::kInt64);
  auto overflow = torch::zeros({}, torch::kBool);
  if (nq == 0 || ns == 0) return {index, count, max_cand, overflow};

  const scalar_t* q = query.data_ptr<scalar_t>();
  const scalar_t* s = source.data_ptr<scalar_t>();
  const bool batched = query_batch.defined() && query_batch.numel() > 0;
  const int64_t* qb = batched ? query_batch.data_ptr<int64_t>() : nullptr;
  const int64_t* sb = batched ? source_batch.data_ptr<int64_t>() : nullptr;
  const bool* qa = (query_active.defined() && query_active.numel() > 0) ? query_active.data_ptr<bool>() : nullptr;
  const bool* sa = (source_active.defined() && source_active.numel() > 0) ? source_active.data_ptr<bool>() : nullptr;

  // Grid bounds over active points, one cell of margin below (as the torch reference).
  scalar_t lo[3], hi[3];
  for (int a = 0; a < dim; ++a) {
    lo[a] = std::numeric_limits<scalar_t>::max();
    hi[a] = std::numeric_limits<scalar_t>::lowest();
  }
  auto extend = [&](const scalar_t* x, int64_t n, const bool* act) {
    for (int64_t i = 0; i < n; ++i) {
      if (act && !act[i]) continue;
      for (int a = 0; a < dim; ++a) {
        lo[a] = std::min(lo[a], x[i * dim + a]);
        hi[a] = std::max(hi[a], x[i * dim + a]);
      }
    }
  };
  extend(q, nq, qa);
  extend(s, ns, sa);
  bool finite = true;
  for (int a = 0; a < dim; ++a) {
    if (!std::isfinite(lo[a]) || !std::isfinite(hi[a]) || lo[a] > hi[a]) {
      finite = false;
      lo[a] = hi[a] = 0;
    }
    lo[a] = lo[a] - radius;
  }
  int64_t dims[3] = {1, 1, 1};
  double n_cells_d = 1.0;
  for (int a = 0; a < dim; ++a) {
    double n = std::floor(static_cast<double>((hi[a] - lo[a]) / radius)) + 2.0;
    n = std::max(n, 3.0);
    n_cells_d *= n;
    dims[a] = n < 4.0e18 ? static_cast<int64_t>(n) : static_cast<int64_t>(4.0e18);
  }
  int64_t n_batches = 1;
  if (batched) {
    for (int64_t i = 0; i < ns; ++i) n_batches = std::max(n_batches, sb[i] + 1);
    for (int64_t i = 0; i < nq; ++i) n_batches = std::max(n_batches, qb[i] + 1);
  }
  if (!finite || n_cells_d * static_cast<double>(n_batches) > 4.611686018427388e18) {
    overflow.fill_(true);
    return {index, count, max_cand, overflow};
  }
  const int64_t stride1 = dims[0], stride2 = dims[0] * dims[1];
  const int64_t n_cells = dim == 3 ? stride2 * dims[2] : stride2;

  auto cell = [&](const scalar_t* x, int a) -> int64_t {
    int64_t c = static_cast<int64_t>(std::floor((x[a] - lo[a]) / radius));
    return std::min(std::max(c, int64_t(1)), dims[a] - 2);
  };
  auto key_of = [&](int64_t c0, int64_t c1, int64_t c2, int64_t b) -> int64_t {
    return c0 + c1 * stride1 + (dim == 3 ? c2 * stride2 : 0) + b * n_cells;
  };

  // Sort sources by cell key, stable (equal keys keep index order, as in the reference).
  // Dense grids (the usual case) use a counting sort with a cell-start table, O(N + cells);
  // sparse grids (widely spread points) fall back to a comparison sort and binary search.
  const int64_t inactive_key = std::numeric_limits<int64_t>::max();
  const int64_t total_cells = n_cells * n_batches;
  const bool dense = total_cells <= 8 * (ns + nq) + (int64_t(1) << 20);
  std::vector<int64_t> skey(ns), perm(ns);
  parallel_for(ns, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      const scalar_t* x = s + i * dim;
      skey[i] = (sa && !sa[i]) ? inactive_key
                               : key_of(cell(x, 0), cell(x, 1), dim == 3 ? cell(x, 2) : 0, batched ? sb[i] : 0);
    }
  });
  std::vector<int64_t> cell_start;
  if (dense) {
    cell_start.assign(total_cells + 2, 0);
    for (int64_t i = 0; i < ns; ++i)
      if (skey[i] != inactive_key) ++cell_start[skey[i] + 1];
    for (int64_t c = 0; c <= total_cells; ++c) cell_start[c + 1] += cell_start[c];
    std::vector<int64_t> fill(cell_start.begin(), cell_start.end() - 1);
    int64_t n_inactive = cell_start[total_cells];
    for (int64_t i = 0; i < ns; ++i) perm[skey[i] == inactive_key ? n_inactive++ : fill[skey[i]]++] = i;
  } else {
    for (int64_t i = 0; i < ns; ++i) perm[i] = i;
    std::stable_sort(perm.begin(), perm.end(), [&](int64_t a, int64_t b) { return skey[a] < skey[b]; });
  }
  std::vector<int64_t> sorted_key(ns);
  std::vector<scalar_t> sorted_pos(ns * dim);
  parallel_for(ns, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      sorted_key[i] = skey[perm[i]];
      for (int a = 0; a < dim; ++a) sorted_pos[i * dim + a] = s[perm[i] * dim + a];
    }
  });
  // Positions in sorted order [first, last) of the cells with keys k .. k + 2.
  auto run_range = [&](int64_t k, int64_t& f, int64_t& l) {
    if (dense) {
      f = cell_start[k];
      l = cell_start[std::min(k + 3, total_cells)];
    } else {
      auto first = std::lower_bound(sorted_key.begin(), sorted_key.end(), k);
      f = first - sorted_key.begin();
      l = std::upper_bound(first, sorted_key.end(), k + 2) - sorted_key.begin();
    }
  };

  int64_t* out = index.data_ptr<int64_t>();
  int64_t* cnt = count.data_ptr<int64_t>();
  const int n_runs = dim == 3 ? 9 : 3;
  std::atomic<int64_t> global_max_run{0};
  parallel_for(nq, 256, [&](int64_t begin, int64_t end) {
    std::vector<int64_t> found;
    found.reserve(256);
    int64_t local_max_run = 0;
    for (int64_t i = begin; i < end; ++i) {
      if (qa && !qa[i]) continue;
      const scalar_t* x = q + i * dim;
      const int64_t c0 = cell(x, 0), c1 = cell(x, 1), c2 = dim == 3 ? cell(x, 2) : 0;
      const int64_t b = batched ? qb[i] : 0;
      found.clear();
      for (int r = 0; r < n_runs; ++r) {
        const int64_t o1 = r % 3 - 1, o2 = dim == 3 ? r / 3 - 1 : 0;
        int64_t f, l;
        run_range(key_of(c0 - 1, c1 + o1, c2 + o2, b), f, l);
        local_max_run = std::max(local_max_run, l - f);
        for (int64_t j = f; j < l; ++j) {
          const scalar_t* y = sorted_pos.data() + j * dim;
          scalar_t d2 = 0;
          for (int a = 0; a < dim; ++a) {
            const scalar_t d = x[a] - y[a];
            d2 += d * d;
          }
          if (d2 < r2) found.push_back(perm[j]);
        }
      }
      std::sort(found.begin(), found.end());
      const int64_t n = static_cast<int64_t>(found.size());
      cnt[i] = n;
      const int64_t m = std::min(n, capacity);
      for (int64_t k = 0; k < m; ++k) out[i * capacity + k] = found[k];
    }
    int64_t prev = global_max_run.load();
    while (prev < local_max_run && !global_max_run.compare_exchange_weak(prev, local_max_run)) {
    }
  });
  max_cand.fill_(global_max_run.load() * n_runs);
  overflow.fill_(count.max().item<int64_t>() > capacity);
  return {index, count, max_cand, overflow};
}

}  // namespace

std::vector<torch::Tensor> neighbors_cpu(torch::Tensor query, torch::Tensor source, double radius, int64_t capacity,
                                         torch::Tensor query_batch, torch::Tensor source_batch,
                                         torch::Tensor query_active, torch::Tensor source_active) {
  TORCH_CHECK(query.device().is_cpu() && source.device().is_cpu(), "neighbors_cpu: tensors must be on the CPU");
  TORCH_CHECK(query.dim() == 2 && (query.size(1) == 2 || query.size(1) == 3), "query must be (N, 2) or (N, 3)");
  TORCH_CHECK(source.dim() == 2 && source.size(1) == query.size(1), "source must be (Ns, dim) like query");
  TORCH_CHECK(query.scalar_type() == source.scalar_type(), "query and source must have the same dtype");
  query = query.contiguous();
  source = source.contiguous();
  auto c = [](const torch::Tensor& t) { return t.defined() ? t.contiguous() : t; };
  std::vector<torch::Tensor> result;
  AT_DISPATCH_FLOATING_TYPES(query.scalar_type(), "neighbors_cpu", [&] {
    result = neighbors_impl<scalar_t>(query, source, radius, capacity, c(query_batch), c(source_batch),
                                      c(query_active), c(source_active));
  });
  return result;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("neighbors_cpu", &neighbors_cpu, "fixed-capacity neighbour table"); }

// Fixed-capacity neighbour tables on the GPU, same contract as neighbors_cpu.cpp and
// torchsph.neighbors.neighbors_torch. Free of host synchronisation: grid bounds, sizes
// and flags stay on the device and kernels read them from device memory.
//   1. bounds (ATen reductions), 2. cell keys (kernel), 3. stable sort (ATen),
//   4. one thread per query: 3^(dim-1) runs found by binary search in the sorted keys,
//      distance filter, insertion into the row kept sorted (the K smallest indices).
// The stream comes from Python (torch.cuda.current_stream().cuda_stream) so that this
// file needs only the CUDA runtime and the CPU-side torch headers: it then compiles on
// machines whose torch is a CPU build (the CI compile check).
#include <torch/extension.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <vector>

namespace {

struct GridView {
  const double* lo;      // (dim,) lower corner incl. one cell of margin
  const int64_t* dims;   // (dim,) cells per axis
  const int64_t* n_cells;
};

template <typename scalar_t>
__device__ __forceinline__ int64_t cell_of(scalar_t x, double lo, int64_t n, double radius) {
  int64_t c = static_cast<int64_t>(floor((static_cast<double>(x) - lo) / radius));
  c = c < 1 ? 1 : c;
  return c > n - 2 ? n - 2 : c;
}

__device__ __forceinline__ int64_t key_of(const int64_t* c, const int64_t* dims, int dim, int64_t n_cells, int64_t b) {
  int64_t k = c[0], stride = 1;
  for (int a = 1; a < dim; ++a) {
    stride *= dims[a - 1];
    k += c[a] * stride;
  }
  return k + b * n_cells;
}

template <typename scalar_t>
__global__ void keys_kernel(const scalar_t* __restrict__ x, int64_t n, int dim, double radius, GridView g,
                            const int64_t* __restrict__ batch, const bool* __restrict__ active, int64_t* keys) {
  int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= n) return;
  if (active && !active[i]) {
    keys[i] = INT64_MAX;
    return;
  }
  int64_t c[3];
  for (int a = 0; a < dim; ++a) c[a] = cell_of(x[i * dim + a], g.lo[a], g.dims[a], radius);
  keys[i] = key_of(c, g.dims, dim, *g.n_cells, batch ? batch[i] : 0);
}

__device__ __forceinline__ int64_t lower_bound(const int64_t* a, int64_t n, int64_t v) {
  int64_t lo = 0, hi = n;
  while (lo < hi) {
    int64_t mid = (lo + hi) >> 1;
    if (a[mid] < v) lo = mid + 1; else hi = mid;
  }
  return lo;
}

template <typename scalar_t>
__global__ void query_kernel(const scalar_t* __restrict__ q, int64_t nq, const scalar_t* __restrict__ sorted_pos,
                             const int64_t* __restrict__ sorted_keys, const int64_t* __restrict__ perm, int64_t ns,
                             int dim, double radius, GridView g, const int64_t* __restrict__ qbatch,
                             const bool* __restrict__ qactive, int64_t capacity, int64_t* __restrict__ out,
                             int64_t* __restrict__ count, unsigned long long* max_run) {
  int64_t i = blockIdx.x * static_cast<int64_t>(blockDim.x) + threadIdx.x;
  if (i >= nq) return;
  int64_t* row = out + i * capacity;
  if (qactive && !qactive[i]) {
    count[i] = 0;
    return;
  }
  const scalar_t r2 = static_cast<scalar_t>(radius * radius);  // rounded once, as torch does
  int64_t c[3];
  for (int a = 0; a < dim; ++a) c[a] = cell_of(q[i * dim + a], g.lo[a], g.dims[a], radius);
  const int64_t b = qbatch ? qbatch[i] : 0;
  const int n_runs = dim == 3 ? 9 : 3;
  int64_t n = 0, longest = 0;
  for (int r = 0; r < n_runs; ++r) {
    int64_t cc[3] = {c[0] - 1, c[1] + (r % 3) - 1, dim == 3 ? c[2] + r / 3 - 1 : 0};
    const int64_t k_lo = key_of(cc, g.dims, dim, *g.n_cells, b);
    const int64_t f = lower_bound(sorted_keys, ns, k_lo);
    const int64_t l = lower_bound(sorted_keys, ns, k_lo + 3);  // keys k_lo .. k_lo + 2
    longest = l - f > longest ? l - f : longest;
    for (int64_t j = f; j < l; ++j) {
      scalar_t d2 = 0;
      for (int a = 0; a < dim; ++a) {
        const scalar_t d = q[i * dim + a] - sorted_pos[j * dim + a];
        d2 += d * d;
      }
      if (!(d2 < r2)) continue;
      const int64_t id = perm[j];
      // Keep the K smallest ids, sorted: insertion into the row.
      int64_t m = n < capacity ? n : capacity;
      if (m == capacity && id >= row[capacity - 1]) { ++n; continue; }
      int64_t p = m < capacity ? m : capacity - 1;
      while (p > 0 && row[p - 1] > id) { row[p] = row[p - 1]; --p; }
      row[p] = id;
      ++n;
    }
  }
  count[i] = n;
  atomicMax(max_run, static_cast<unsigned long long>(longest));
}

torch::Tensor masked_bound(const torch::Tensor& x, const torch::Tensor& active, bool lower) {
  auto xd = x.to(torch::kFloat64);
  if (active.numel() > 0) {
    const double fill = lower ? std::numeric_limits<double>::infinity() : -std::numeric_limits<double>::infinity();
    xd = torch::where(active.unsqueeze(1), xd, torch::full_like(xd, fill));
  }
  return lower ? std::get<0>(xd.min(0)) : std::get<0>(xd.max(0));
}

}  // namespace

std::vector<torch::Tensor> neighbors_cuda(torch::Tensor query, torch::Tensor source, double radius, int64_t capacity,
                                          torch::Tensor query_batch, torch::Tensor source_batch,
                                          torch::Tensor query_active, torch::Tensor source_active,
                                          int64_t stream_handle) {
  TORCH_CHECK(query.is_cuda() && source.is_cuda(), "neighbors_cuda: tensors must be on a CUDA device");
  TORCH_CHECK(query.dim() == 2 && (query.size(1) == 2 || query.size(1) == 3), "query must be (N, 2) or (N, 3)");
  TORCH_CHECK(source.dim() == 2 && source.size(1) == query.size(1), "source must be (Ns, dim) like query");
  TORCH_CHECK(query.scalar_type() == source.scalar_type(), "query and source must have the same dtype");
  const int64_t nq = query.size(0), ns = source.size(0);
  const int dim = static_cast<int>(query.size(1));
  auto i64 = query.options().dtype(torch::kInt64);
  auto index = torch::full({nq, capacity}, ns, i64);
  auto count = torch::zeros({nq}, i64);
  if (nq == 0 || ns == 0) {
    return {index, count, torch::zeros({}, i64), torch::zeros({}, query.options().dtype(torch::kBool))};
  }
  query = query.contiguous();
  source = source.contiguous();
  const bool batched = query_batch.numel() > 0;
  if (batched) {
    query_batch = query_batch.contiguous();
    source_batch = source_batch.contiguous();
  }
  if (query_active.numel() > 0) query_active = query_active.contiguous();
  if (source_active.numel() > 0) source_active = source_active.contiguous();

  // Grid on the device: lo = min - radius, dims = floor((max - lo) / radius) + 2 (>= 3).
  auto lo = torch::minimum(masked_bound(query, query_active, true), masked_bound(source, source_active, true));
  auto hi = torch::maximum(masked_bound(query, query_active, false), masked_bound(source, source_active, false));
  auto finite = torch::isfinite(lo).all().logical_and(torch::isfinite(hi).all());
  lo = torch::where(torch::isfinite(lo), lo, torch::zeros_like(lo)) - radius;
  hi = torch::where(torch::isfinite(hi), hi, torch::zeros_like(hi));
  auto dims_d = torch::clamp_min(torch::floor((hi - lo) / radius) + 2.0, 3.0);
  auto n_batches = batched ? torch::maximum(query_batch.max(), source_batch.max()) + 1 : torch::ones({}, i64);
  auto total = dims_d.prod() * n_batches.to(torch::kFloat64);
  auto too_big = total.gt(4.611686018427388e18).logical_or(finite.logical_not());
  auto dims = torch::clamp_max(dims_d, 4.0e18).to(torch::kInt64).contiguous();
  auto n_cells = dims.prod().reshape({});
  lo = lo.contiguous();
  GridView g{lo.data_ptr<double>(), dims.data_ptr<int64_t>(), n_cells.data_ptr<int64_t>()};

  auto stream = reinterpret_cast<cudaStream_t>(stream_handle);
  const int threads = 256;
  auto keys = torch::empty({ns}, i64);
  auto max_run = torch::zeros({}, i64);
  AT_DISPATCH_FLOATING_TYPES(query.scalar_type(), "neighbors_cuda", [&] {
    keys_kernel<scalar_t><<<(ns + threads - 1) / threads, threads, 0, stream>>>(
        source.data_ptr<scalar_t>(), ns, dim, radius, g, batched ? source_batch.data_ptr<int64_t>() : nullptr,
        source_active.numel() > 0 ? source_active.data_ptr<bool>() : nullptr, keys.data_ptr<int64_t>());
    auto sorted = keys.sort(/*stable=*/true, /*dim=*/0, /*descending=*/false);
    auto sorted_keys = std::get<0>(sorted).contiguous();
    auto perm = std::get<1>(sorted).contiguous();
    auto sorted_pos = source.index_select(0, perm).contiguous();
    query_kernel<scalar_t><<<(nq + threads - 1) / threads, threads, 0, stream>>>(
        query.data_ptr<scalar_t>(), nq, sorted_pos.data_ptr<scalar_t>(), sorted_keys.data_ptr<int64_t>(),
        perm.data_ptr<int64_t>(), ns, dim, radius, g, batched ? query_batch.data_ptr<int64_t>() : nullptr,
        query_active.numel() > 0 ? query_active.data_ptr<bool>() : nullptr, capacity, index.data_ptr<int64_t>(),
        count.data_ptr<int64_t>(), reinterpret_cast<unsigned long long*>(max_run.data_ptr<int64_t>()));
  });
  const cudaError_t err = cudaGetLastError();
  TORCH_CHECK(err == cudaSuccess, "neighbors_cuda: kernel launch failed: ", cudaGetErrorString(err));
  auto max_cand = max_run * static_cast<int64_t>(dim == 3 ? 9 : 3);
  auto overflow = count.max().gt(capacity).logical_or(too_big);
  return {index, count, max_cand, overflow};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("neighbors_cuda", &neighbors_cuda, "fixed-capacity neighbour table"); }

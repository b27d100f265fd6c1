// Fused SPH pair sums on the CPU: one entry point, `pair_sum_cpu`, that runs the row
// function of an op code (sph_kernels.h) over every query row, rows split into contiguous
// chunks, one per thread. Contract and formulas: torchsph/ops/pairs.py and sph_kernels.h.
//
// Threads: short-lived std::threads, as many as torch.get_num_threads() (at least 2048 rows
// each), joined before returning: no OpenMP, no thread waits by spinning. As in
// neighbors_cpu.cpp, the kernel starts no torch parallel op (outputs are allocated empty and
// every element is written by its row), so torch's OpenMP workers stay asleep.
//
// Registered with the dispatcher under the extension's own namespace
// (torch.ops.<extension name>.pair_sum_cpu), so the file needs no pybind module of its own
// beside the neighbour kernel's in the same extension.
#include <ATen/Parallel.h>
#include <torch/extension.h>
#include <torch/library.h>

#include <algorithm>
#include <thread>
#include <vector>

#include "pairs/sph_kernels.h"

namespace {

using torchsph_pairs::Args;

template <typename F>
void parallel_rows(int64_t n, int64_t grain, const F& fn) {
  const int64_t threads = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (n + grain - 1) / grain));
  const int64_t chunk = (n + threads - 1) / threads;
  std::vector<std::thread> pool;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t b = std::min(n, t * chunk), e = std::min(n, b + chunk);
    pool.emplace_back([&fn, b, e] { fn(b, e); });
  }
  fn(0, std::min(n, chunk));
  for (auto& th : pool) th.join();
}

at::Tensor checked(const c10::optional<at::Tensor>& t, const at::Tensor& like, const char* name, int64_t rows,
                   int64_t cols) {
  if (!t.has_value() || !t->defined()) return at::Tensor();
  TORCH_CHECK(t->device() == like.device(), name, " must be on ", like.device());
  TORCH_CHECK(t->scalar_type() == like.scalar_type(), name, " must have dtype ", like.scalar_type());
  TORCH_CHECK(t->size(0) == rows && (cols == 0 ? t->dim() == 1 : (t->dim() == 2 && t->size(1) == cols)), name,
              " has the wrong shape");
  return t->contiguous();
}

}  // namespace

// Runs op `op` (torchsph_pairs::Op). Inputs as in torchsph/ops/pairs.py: xq (N, D), xs (Ns, D),
// index (N, K) int64, count (N,) int64; optional m (Ns,), q (N,), v (N, D), vol (N,), g (N,) or
// (N, D). params: [h, h^2, c_density, c_spiky, c_visc, kernel, w_dx, tensile_r, tensile_n];
// periods: D floats (0 = open axis). Returns the op's outputs (see output_kinds).
std::vector<at::Tensor> pair_sum_cpu(int64_t op, const at::Tensor& xq_in, const at::Tensor& xs_in,
                                     const at::Tensor& index_in, const at::Tensor& count_in,
                                     const c10::optional<at::Tensor>& m_in, const c10::optional<at::Tensor>& q_in,
                                     const c10::optional<at::Tensor>& v_in, const c10::optional<at::Tensor>& vol_in,
                                     const c10::optional<at::Tensor>& g_in, at::ArrayRef<double> params,
                                     at::ArrayRef<double> periods) {
  int kinds[3];
  TORCH_CHECK(torchsph_pairs::output_kinds(static_cast<int>(op), kinds), "pair_sum_cpu: unknown op ", op);
  TORCH_CHECK(xq_in.device().is_cpu(), "pair_sum_cpu: tensors must be on the CPU");
  TORCH_CHECK(xq_in.dim() == 2 && (xq_in.size(1) == 2 || xq_in.size(1) == 3), "positions must be (N, 2) or (N, 3)");
  TORCH_CHECK(xs_in.dim() == 2 && xs_in.size(1) == xq_in.size(1), "source positions must be (Ns, dim)");
  TORCH_CHECK(xq_in.scalar_type() == at::kFloat || xq_in.scalar_type() == at::kDouble, "float32 or float64 only");
  TORCH_CHECK(xs_in.scalar_type() == xq_in.scalar_type(), "source positions must have the query dtype");
  TORCH_CHECK(index_in.scalar_type() == at::kLong && count_in.scalar_type() == at::kLong, "index/count: int64");
  const int64_t n = xq_in.size(0), dim = xq_in.size(1), ns = xs_in.size(0);
  TORCH_CHECK(index_in.dim() == 2 && index_in.size(0) == n && count_in.dim() == 1 && count_in.size(0) == n,
              "index must be (N, K) and count (N,)");
  TORCH_CHECK(params.size() == 9, "params must have 9 entries");
  TORCH_CHECK(static_cast<int64_t>(periods.size()) == dim, "periods must have dim entries");
  const bool grad_vec = op == torchsph_pairs::kViscosityBackward || op == torchsph_pairs::kPressureFluidBackward ||
                        op == torchsph_pairs::kPressureBoundaryBackward || op == torchsph_pairs::kShiftingBackward;
  auto xq = xq_in.contiguous(), xs = xs_in.contiguous(), index = index_in.contiguous(), count = count_in.contiguous();
  auto m = checked(m_in, xq, "mass", ns, 0), q = checked(q_in, xq, "q", n, 0);
  auto v = checked(v_in, xq, "velocity", n, dim), vol = checked(vol_in, xq, "volume", n, 0);
  auto g = checked(g_in, xq, "grad", n, grad_vec ? dim : 0);

  std::vector<at::Tensor> outs;
  for (int k = 0; k < 3; ++k) {
    if (kinds[k] == 1) outs.push_back(at::empty({n}, xq.options()));
    if (kinds[k] == 2) outs.push_back(at::empty({n, dim}, xq.options()));
  }
  AT_DISPATCH_FLOATING_TYPES(xq.scalar_type(), "pair_sum_cpu", [&] {
    using T = scalar_t;
    Args<T> a;
    a.xq = xq.data_ptr<T>();
    a.xs = xs.data_ptr<T>();
    a.index = index.data_ptr<int64_t>();
    a.count = count.data_ptr<int64_t>();
    a.n = n;
    a.K = index.size(1);
    a.ns = ns;
    a.h = static_cast<T>(params[0]);
    a.h2 = static_cast<T>(params[1]);
    a.c_density = static_cast<T>(params[2]);
    a.c_spiky = static_cast<T>(params[3]);
    a.c_visc = static_cast<T>(params[4]);
    a.kernel = static_cast<int>(params[5]);
    a.w_dx = static_cast<T>(params[6]);
    a.tensile_r = static_cast<T>(params[7]);
    a.tensile_n = static_cast<int>(params[8]);
    for (int64_t c = 0; c < dim; ++c) {
      a.len[c] = static_cast<T>(periods[c]);
      a.half[c] = static_cast<T>(0.5 * periods[c]);
    }
    a.m = m.defined() ? m.data_ptr<T>() : nullptr;
    a.q = q.defined() ? q.data_ptr<T>() : nullptr;
    a.v = v.defined() ? v.data_ptr<T>() : nullptr;
    a.vol = vol.defined() ? vol.data_ptr<T>() : nullptr;
    a.g = g.defined() ? g.data_ptr<T>() : nullptr;
    a.out0 = outs.size() > 0 ? outs[0].data_ptr<T>() : nullptr;
    a.out1 = outs.size() > 1 ? outs[1].data_ptr<T>() : nullptr;
    a.out2 = outs.size() > 2 ? outs[2].data_ptr<T>() : nullptr;
    const int o = static_cast<int>(op);
    parallel_rows(n, 2048, [&](int64_t b, int64_t e) {
      if (dim == 2) {
        for (int64_t i = b; i < e; ++i) torchsph_pairs::run_row<T, 2>(o, a, i);
      } else {
        for (int64_t i = b; i < e; ++i) torchsph_pairs::run_row<T, 3>(o, a, i);
      }
    });
  });
  return outs;
}

// The library namespace is the extension's name (unique per build and instruction set), so
// that several builds can be loaded in one process; Python finds it as ext.__name__.
#define TORCHSPH_PAIRS_LIBRARY(ns, m) TORCH_LIBRARY(ns, m)
TORCHSPH_PAIRS_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def(
      "pair_sum_cpu(int op, Tensor xq, Tensor xs, Tensor index, Tensor count, Tensor? m, Tensor? q, Tensor? v, "
      "Tensor? vol, Tensor? g, float[] params, float[] periods) -> Tensor[]",
      &pair_sum_cpu);
}

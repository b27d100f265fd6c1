// Trilinear particle-grid transfers on the CPU (formulas: grid_transfer.h; contract:
// torchsph/ops/grid.py). Gather and position gradient split the particles into contiguous
// chunks, one per thread; the scatter splits the channels between threads (each thread
// walks every particle for its own channels), so no two threads write one element and the
// sums are deterministic; the cell moments likewise. Threads: common/parallel.h (the scatter
// zeroes its own channels, so no fill starts a torch parallel op).
#include <torch/extension.h>
#include <torch/library.h>

#include "common/parallel.h"
#include "grid/grid_call.h"

namespace {

template <typename T, int D>
void run(const torchsph_grid::Args<T>& a, int op, int64_t m) {
  using namespace torchsph_grid;
  if (op == kGather) {
    torchsph_threads::parallel_chunks(a.n, 2048, [&](int64_t, int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) gather_row<T, D>(a, i);
    });
  } else if (op == kPositionGrad) {
    torchsph_threads::parallel_chunks(a.n, 2048, [&](int64_t, int64_t b, int64_t e) {
      for (int64_t i = b; i < e; ++i) position_grad_row<T, D>(a, i);
    });
  } else {
    // One channel range per thread (each walks every particle); few particles: one thread.
    const int64_t grain = a.n >= 4096 ? 1 : a.c;
    torchsph_threads::parallel_chunks(a.c, grain, [&](int64_t, int64_t k0, int64_t k1) {
      for (int64_t r = 0; r < m; ++r)
        for (int64_t k = k0; k < k1; ++k) a.out[r * a.c + k] = T(0);
      const auto add = [](T* p, T v) { *p += v; };
      if (op == kScatter) {
        for (int64_t i = 0; i < a.n; ++i) scatter_particle<T, D>(a, i, k0, k1, add);
      } else {
        for (int64_t i = 0; i < a.n; ++i) cell_moments_particle<T, D>(a, i, k0, k1, add);
      }
    });
  }
}

}  // namespace

// op: 0 gather, 1 scatter, 2 position gradient, 3 cell moments (grid_transfer.h). x (N, D); scene (N,)
// int64 or None; a, b as in grid_transfer.h; size: grid rows of a scatter; origin (D,) m,
// cell_size m, shape (D,) cells, periodic (D,) 0/1.
at::Tensor grid_transfer_cpu(int64_t op, const at::Tensor& x, const c10::optional<at::Tensor>& scene,
                             const at::Tensor& a, const c10::optional<at::Tensor>& b, int64_t size,
                             at::ArrayRef<double> origin, double cell_size, at::ArrayRef<int64_t> shape,
                             at::ArrayRef<int64_t> periodic) {
  TORCH_CHECK(x.device().is_cpu(), "grid_transfer_cpu: tensors must be on the CPU");
  const auto call = torchsph_grid::prepare_call("grid_transfer_cpu", op, x, scene, a, b, size, origin, shape, periodic);
  AT_DISPATCH_FLOATING_TYPES(call.x.scalar_type(), "grid_transfer_cpu", [&] {
    const auto args = torchsph_grid::make_args<scalar_t>(call, origin, cell_size, shape, periodic);
    if (call.dim == 2) {
      run<scalar_t, 2>(args, call.op, call.m);
    } else {
      run<scalar_t, 3>(args, call.op, call.m);
    }
  });
  return call.out;
}

TORCH_LIBRARY_FRAGMENT(TORCH_EXTENSION_NAME, m) {
  m.def(
      "grid_transfer_cpu(int op, Tensor x, Tensor? scene, Tensor a, Tensor? b, int size, float[] origin, "
      "float cell_size, int[] shape, int[] periodic) -> Tensor",
      &grid_transfer_cpu);
}

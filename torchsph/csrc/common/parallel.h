// The CPU kernels' threading: [0, n) split into contiguous chunks of at least `grain`, one
// per thread, as many threads as torch.get_num_threads(); fn(thread, begin, end), thread
// 0 .. threads - 1 (for per-thread scratch), each chunk run exactly once whatever the
// runtime, so results depend on the thread count only.
//
// Where torch runs its own ops on GNU OpenMP (libgomp; torchsph/ops/build.py decides and
// compiles with -fopenmp -DTORCHSPH_TORCH_OPENMP), the chunks run on torch's OpenMP
// threads: the dynamic loader gives this library the libgomp torch has already loaded (same
// soname), so there is one thread pool, no runtime of our own. That matters on a machine
// with few cores: after each torch op its OpenMP workers spin-wait for new work for a few
// milliseconds, and short-lived threads of our own would share the cores with those
// spinning workers (the 44,649-particle step ran 1.5x slower on 2 threads than with the
// workers passive; README, "Performance"). Elsewhere (another OpenMP runtime, or none):
// short-lived std::threads joined before returning.
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <exception>
#include <thread>
#include <vector>

#if defined(TORCHSPH_TORCH_OPENMP) && defined(_OPENMP)
#include <omp.h>

#include <atomic>
#define TORCHSPH_USE_OPENMP 1
#endif

namespace torchsph_threads {

// The number of threads (and chunks) parallel_chunks(n, grain, ...) runs.
inline int64_t chunk_threads(int64_t n, int64_t grain) {
  return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (n + grain - 1) / grain));
}

template <typename F>
void parallel_chunks(int64_t n, int64_t grain, const F& fn) {
  const int64_t threads = chunk_threads(n, grain);
  const int64_t chunk = (n + threads - 1) / threads;
  auto run = [&](int64_t t) {
    const int64_t b = std::min(n, t * chunk);
    fn(t, b, std::min(n, b + chunk));
  };
  if (threads == 1) {
    run(0);
    return;
  }
#if defined(TORCHSPH_USE_OPENMP)
  if (omp_in_parallel()) {  // called from inside a parallel region: the same chunks, in turn
    for (int64_t t = 0; t < threads; ++t) run(t);
    return;
  }
  std::exception_ptr error;
  std::atomic_flag failed = ATOMIC_FLAG_INIT;
#pragma omp parallel
  {
    // No num_threads clause (as at::parallel_for: it misbehaves in GOMP's pool); a team of
    // another size still runs every chunk once.
    for (int64_t t = omp_get_thread_num(); t < threads; t += omp_get_num_threads()) {
      try {
        run(t);
      } catch (...) {
        if (!failed.test_and_set()) error = std::current_exception();
      }
    }
  }
  if (error) std::rethrow_exception(error);
#else
  std::vector<std::thread> pool;
  for (int64_t t = 1; t < threads; ++t) pool.emplace_back([&run, t] { run(t); });
  run(0);
  for (auto& th : pool) th.join();
#endif
}

// Whether parallel_chunks runs on torch's OpenMP threads (build.py's -DTORCHSPH_TORCH_OPENMP).
inline bool uses_torch_openmp() {
#if defined(TORCHSPH_USE_OPENMP)
  return true;
#else
  return false;
#endif
}

}  // namespace torchsph_threads

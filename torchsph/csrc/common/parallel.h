// The CPU kernels' threading: [0, n) split into contiguous chunks of at least `grain`, one
// per thread, as many threads as torch.get_num_threads(); fn(thread, begin, end), thread
// 0 .. threads - 1 (for per-thread scratch). Short-lived std::threads joined
// before returning: no OpenMP runtime of our own, no thread waits by spinning, and no torch
// parallel op is started, so torch's OpenMP workers stay asleep (neighbors_cpu.cpp says why).
#pragma once

#include <ATen/Parallel.h>

#include <algorithm>
#include <cstdint>
#include <thread>
#include <vector>

namespace torchsph_threads {

// The number of threads (and chunks) parallel_chunks(n, grain, ...) runs.
inline int64_t chunk_threads(int64_t n, int64_t grain) {
  return std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), (n + grain - 1) / grain));
}

template <typename F>
void parallel_chunks(int64_t n, int64_t grain, const F& fn) {
  const int64_t threads = chunk_threads(n, grain);
  const int64_t chunk = (n + threads - 1) / threads;
  std::vector<std::thread> pool;
  for (int64_t t = 1; t < threads; ++t) {
    const int64_t b = std::min(n, t * chunk), e = std::min(n, b + chunk);
    pool.emplace_back([&fn, t, b, e] { fn(t, b, e); });
  }
  fn(0, 0, std::min(n, chunk));
  for (auto& th : pool) th.join();
}

}  // namespace torchsph_threads

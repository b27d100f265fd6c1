// Fused SPH pair sums on the GPU: the row functions of sph_kernels.h (the same code as the
// CPU kernels), one thread per query row, nothing stored per pair, no atomics. The stream
// comes from Python (torch.cuda.current_stream().cuda_stream), as in neighbors_cuda.cu, so
// that the file needs only the CUDA runtime and the CPU-side torch headers. Free of host
// synchronisation: shapes and parameters are host values, counts are read on the device.
//
// Registered with the dispatcher under the extension's own namespace
// (torch.ops.<extension name>.pair_sum_cuda).
#include <torch/extension.h>
#include <torch/library.h>
#include <cuda_runtime.h>

#include <vector>

#include "pairs/pair_call.h"

namespace {

using torchsph_pairs::Args;

template <typename T, int D>
__global__ void rows_kernel(int op, Args<T> a) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i < a.n) torchsph_pairs::run_row<T, D>(op, a, i);
}

}  // namespace

// Same contract as pair_sum_cpu (pairs_cpu.cpp), plus the CUDA stream handle.
std::vector<at::Tensor> pair_sum_cuda(int64_t op, const at::Tensor& xq, const at::Tensor& xs,
                                      const at::Tensor& index, const at::Tensor& count,
                                      const c10::optional<at::Tensor>& m, const c10::optional<at::Tensor>& q,
                                      const c10::optional<at::Tensor>& v, const c10::optional<at::Tensor>& vol,
                                      const c10::optional<at::Tensor>& g, at::ArrayRef<double> params,
                                      at::ArrayRef<double> periods, int64_t stream_handle) {
  TORCH_CHECK(xq.is_cuda(), "pair_sum_cuda: tensors must be on a CUDA device");
  const auto call =
      torchsph_pairs::prepare_call("pair_sum_cuda", op, xq, xs, index, count, m, q, v, vol, g, params, periods);
  if (call.n == 0) return call.outs;
  auto stream = reinterpret_cast<cudaStream_t>(stream_handle);
  AT_DISPATCH_FLOATING_TYPES(call.xq.scalar_type(), "pair_sum_cuda", [&] {
    const auto a = torchsph_pairs::make_args<scalar_t>(call, params, periods);
    const int threads = 128;
    const int blocks = static_cast<int>((call.n + threads - 1) / threads);
    if (call.dim == 2) {
      rows_kernel<scalar_t, 2><<<blocks, threads, 0, stream>>>(call.op, a);
    } else {
      rows_kernel<scalar_t, 3><<<blocks, threads, 0, stream>>>(call.op, a);
    }
  });
  const cudaError_t err = cudaGetLastError();
  TORCH_CHECK(err == cudaSuccess, "pair_sum_cuda launch failed: ", cudaGetErrorString(err));
  return call.outs;
}

#define TORCHSPH_PAIRS_LIBRARY(ns, m) TORCH_LIBRARY(ns, m)
TORCHSPH_PAIRS_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def(
      "pair_sum_cuda(int op, Tensor xq, Tensor xs, Tensor index, Tensor count, Tensor? m, Tensor? q, Tensor? v, "
      "Tensor? vol, Tensor? g, float[] params, float[] periods, int stream) -> Tensor[]",
      &pair_sum_cuda);
}

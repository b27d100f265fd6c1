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

#include "pairs/sph_kernels.h"

namespace {

using torchsph_pairs::Args;

template <typename T, int D>
__global__ void rows_kernel(int op, Args<T> a) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i < a.n) torchsph_pairs::run_row<T, D>(op, a, i);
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

// Same contract as pair_sum_cpu (pairs_cpu.cpp), plus the CUDA stream handle.
std::vector<at::Tensor> pair_sum_cuda(int64_t op, const at::Tensor& xq_in, const at::Tensor& xs_in,
                                      const at::Tensor& index_in, const at::Tensor& count_in,
                                      const c10::optional<at::Tensor>& m_in, const c10::optional<at::Tensor>& q_in,
                                      const c10::optional<at::Tensor>& v_in, const c10::optional<at::Tensor>& vol_in,
                                      const c10::optional<at::Tensor>& g_in, at::ArrayRef<double> params,
                                      at::ArrayRef<double> periods, int64_t stream_handle) {
  int kinds[3];
  TORCH_CHECK(torchsph_pairs::output_kinds(static_cast<int>(op), kinds), "pair_sum_cuda: unknown op ", op);
  TORCH_CHECK(xq_in.is_cuda(), "pair_sum_cuda: tensors must be on a CUDA device");
  TORCH_CHECK(xq_in.dim() == 2 && (xq_in.size(1) == 2 || xq_in.size(1) == 3), "positions must be (N, 2) or (N, 3)");
  TORCH_CHECK(xs_in.dim() == 2 && xs_in.size(1) == xq_in.size(1), "source positions must be (Ns, dim)");
  TORCH_CHECK(xq_in.scalar_type() == at::kFloat || xq_in.scalar_type() == at::kDouble, "float32 or float64 only");
  TORCH_CHECK(xs_in.scalar_type() == xq_in.scalar_type(), "source positions must have the query dtype");
  TORCH_CHECK(index_in.scalar_type() == at::kLong && count_in.scalar_type() == at::kLong, "index/count: int64");
  TORCH_CHECK(xs_in.device() == xq_in.device() && index_in.device() == xq_in.device() &&
                  count_in.device() == xq_in.device(),
              "all tensors must be on one device");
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
  if (n == 0) return outs;
  auto stream = reinterpret_cast<cudaStream_t>(stream_handle);
  AT_DISPATCH_FLOATING_TYPES(xq.scalar_type(), "pair_sum_cuda", [&] {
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
    const int threads = 128;
    const int blocks = static_cast<int>((n + threads - 1) / threads);
    if (dim == 2) {
      rows_kernel<T, 2><<<blocks, threads, 0, stream>>>(static_cast<int>(op), a);
    } else {
      rows_kernel<T, 3><<<blocks, threads, 0, stream>>>(static_cast<int>(op), a);
    }
  });
  const cudaError_t err = cudaGetLastError();
  TORCH_CHECK(err == cudaSuccess, "pair_sum_cuda launch failed: ", cudaGetErrorString(err));
  return outs;
}

#define TORCHSPH_PAIRS_LIBRARY(ns, m) TORCH_LIBRARY(ns, m)
TORCHSPH_PAIRS_LIBRARY(TORCH_EXTENSION_NAME, m) {
  m.def(
      "pair_sum_cuda(int op, Tensor xq, Tensor xs, Tensor index, Tensor count, Tensor? m, Tensor? q, Tensor? v, "
      "Tensor? vol, Tensor? g, float[] params, float[] periods, int stream) -> Tensor[]",
      &pair_sum_cuda);
}

// Host-side half of a fused pair-sum call, shared by pairs_cpu.cpp and pairs_cuda.cu: the
// argument checks, the output allocation and the packing of tensors and parameters into the
// Args the row functions read (sph_kernels.h). Only the launch differs between the devices.
#pragma once

#include <torch/extension.h>

#include <vector>

#include "pairs/sph_kernels.h"

namespace torchsph_pairs {

// Shape of an output (or of a backward op's incoming gradient) of kind `kind` (output_kinds).
inline std::vector<int64_t> kind_shape(int kind, int64_t n, int64_t dim) {
  switch (kind) {
    case 1:
      return {n};
    case 2:
      return {n, dim};
    case 3:
      return {n, dim, dim};
    default:  // 4
      return {n, dim + 1};
  }
}

// The inputs of one call, checked and contiguous, with its outputs allocated (uninitialised:
// every element is written by its row, so no fill runs a parallel op).
struct PairCall {
  int op = 0;
  int64_t n = 0, dim = 0, ns = 0;
  at::Tensor xq, xs, index, count, m, q, v, vol, g;
  std::vector<at::Tensor> outs;
};

inline at::Tensor checked_input(const c10::optional<at::Tensor>& t, const at::Tensor& like, const char* name,
                                const std::vector<int64_t>& shape) {
  if (!t.has_value() || !t->defined()) return at::Tensor();
  TORCH_CHECK(t->device() == like.device(), name, " must be on ", like.device());
  TORCH_CHECK(t->scalar_type() == like.scalar_type(), name, " must have dtype ", like.scalar_type());
  TORCH_CHECK(t->sizes().vec() == shape, name, " has the wrong shape: ", t->sizes(), " instead of ",
              at::IntArrayRef(shape));
  return t->contiguous();
}

// `who` names the entry point in the error messages.
inline PairCall prepare_call(const char* who, int64_t op, const at::Tensor& xq_in, const at::Tensor& xs_in,
                             const at::Tensor& index_in, const at::Tensor& count_in,
                             const c10::optional<at::Tensor>& m_in, const c10::optional<at::Tensor>& q_in,
                             const c10::optional<at::Tensor>& v_in, const c10::optional<at::Tensor>& vol_in,
                             const c10::optional<at::Tensor>& g_in, at::ArrayRef<double> params,
                             at::ArrayRef<double> periods) {
  int kinds[3];
  TORCH_CHECK(output_kinds(static_cast<int>(op), kinds), who, ": unknown op ", op);
  TORCH_CHECK(xq_in.dim() == 2 && (xq_in.size(1) == 2 || xq_in.size(1) == 3), "positions must be (N, 2) or (N, 3)");
  TORCH_CHECK(xs_in.dim() == 2 && xs_in.size(1) == xq_in.size(1), "source positions must be (Ns, dim)");
  TORCH_CHECK(xq_in.scalar_type() == at::kFloat || xq_in.scalar_type() == at::kDouble, "float32 or float64 only");
  TORCH_CHECK(xs_in.scalar_type() == xq_in.scalar_type(), "source positions must have the query dtype");
  TORCH_CHECK(index_in.scalar_type() == at::kInt && count_in.scalar_type() == at::kInt, "index/count: int32");
  TORCH_CHECK(xs_in.device() == xq_in.device() && index_in.device() == xq_in.device() &&
                  count_in.device() == xq_in.device(),
              "all tensors must be on one device");
  PairCall c;
  c.op = static_cast<int>(op);
  c.n = xq_in.size(0);
  c.dim = xq_in.size(1);
  c.ns = xs_in.size(0);
  TORCH_CHECK(index_in.dim() == 2 && index_in.size(0) == c.n && count_in.dim() == 1 && count_in.size(0) == c.n,
              "index must be (N, K) and count (N,)");
  TORCH_CHECK(params.size() == 9, "params must have 9 entries");
  TORCH_CHECK(static_cast<int64_t>(periods.size()) == c.dim, "periods must have dim entries");
  c.xq = xq_in.contiguous();
  c.xs = xs_in.contiguous();
  c.index = index_in.contiguous();
  c.count = count_in.contiguous();
  c.m = checked_input(m_in, c.xq, "mass", {c.ns});
  c.q = checked_input(q_in, c.xq, "q", {c.n});
  c.v = checked_input(v_in, c.xq, "velocity", {c.n, c.dim});
  c.vol = checked_input(vol_in, c.xq, "volume", {c.n});
  if (c.op >= kBackward) {  // the incoming gradient has the shape of the forward op's output
    int forward[3];
    output_kinds(c.op - kBackward, forward);
    c.g = checked_input(g_in, c.xq, "grad", kind_shape(forward[0], c.n, c.dim));
    TORCH_CHECK(c.g.defined(), who, ": a backward op needs grad");
  }
  for (int k = 0; k < 3; ++k) {
    if (kinds[k] != 0) c.outs.push_back(at::empty(kind_shape(kinds[k], c.n, c.dim), c.xq.options()));
  }
  return c;
}

template <typename T>
Args<T> make_args(const PairCall& c, at::ArrayRef<double> params, at::ArrayRef<double> periods) {
  Args<T> a;
  a.xq = c.xq.data_ptr<T>();
  a.xs = c.xs.data_ptr<T>();
  a.index = c.index.data_ptr<int32_t>();
  a.count = c.count.data_ptr<int32_t>();
  a.n = c.n;
  a.K = c.index.size(1);
  a.ns = c.ns;
  a.h = static_cast<T>(params[0]);
  a.h2 = static_cast<T>(params[1]);
  a.c_density = static_cast<T>(params[2]);
  a.c_spiky = static_cast<T>(params[3]);
  a.c_visc = static_cast<T>(params[4]);
  a.kernel = static_cast<int>(params[5]);
  a.w_dx = static_cast<T>(params[6]);
  a.tensile_r = static_cast<T>(params[7]);
  a.tensile_n = static_cast<int>(params[8]);
  for (int64_t k = 0; k < c.dim; ++k) {
    a.len[k] = static_cast<T>(periods[k]);
    a.half[k] = static_cast<T>(0.5 * periods[k]);
    a.periodic = a.periodic || periods[k] > 0;
  }
  a.m = c.m.defined() ? c.m.data_ptr<T>() : nullptr;
  a.q = c.q.defined() ? c.q.data_ptr<T>() : nullptr;
  a.v = c.v.defined() ? c.v.data_ptr<T>() : nullptr;
  a.vol = c.vol.defined() ? c.vol.data_ptr<T>() : nullptr;
  a.g = c.g.defined() ? c.g.data_ptr<T>() : nullptr;
  a.out0 = c.outs.size() > 0 ? c.outs[0].data_ptr<T>() : nullptr;
  a.out1 = c.outs.size() > 1 ? c.outs[1].data_ptr<T>() : nullptr;
  a.out2 = c.outs.size() > 2 ? c.outs[2].data_ptr<T>() : nullptr;
  return a;
}

}  // namespace torchsph_pairs

// Host-side half of a grid-transfer call, shared by grid_cpu.cpp and grid_cuda.cu: the
// argument checks, the output allocation and the packing into the Args of grid_transfer.h.
// Contract: torchsph/ops/grid.py.
#pragma once

#include <torch/extension.h>

#include <vector>

#include "grid/grid_transfer.h"

namespace torchsph_grid {

struct GridCall {
  int op = 0;
  int64_t n = 0, dim = 0, c = 0, m = 0;
  at::Tensor x, scene, a, b, out;
};

// `size`: rows of the grid (scenes * cells) for a scatter; ignored otherwise.
inline GridCall prepare_call(const char* who, int64_t op, const at::Tensor& x_in, const c10::optional<at::Tensor>& scene_in,
                             const at::Tensor& a_in, const c10::optional<at::Tensor>& b_in, int64_t size,
                             at::ArrayRef<double> origin, at::ArrayRef<int64_t> shape, at::ArrayRef<int64_t> periodic) {
  TORCH_CHECK(op >= kGather && op <= kCellMoments, who, ": unknown op ", op);
  TORCH_CHECK(x_in.dim() == 2 && (x_in.size(1) == 2 || x_in.size(1) == 3), who, ": positions must be (N, 2) or (N, 3)");
  TORCH_CHECK(x_in.scalar_type() == at::kFloat || x_in.scalar_type() == at::kDouble, who, ": float32 or float64 only");
  GridCall call;
  call.op = static_cast<int>(op);
  call.n = x_in.size(0);
  call.dim = x_in.size(1);
  TORCH_CHECK(static_cast<int64_t>(origin.size()) == call.dim && static_cast<int64_t>(shape.size()) == call.dim &&
                  static_cast<int64_t>(periodic.size()) == call.dim,
              who, ": origin, shape and periodic need one entry per axis");
  int64_t cells = 1;
  for (auto s : shape) {
    TORCH_CHECK(s >= 1, who, ": every axis needs at least one cell");
    cells *= s;
  }
  call.x = x_in.contiguous();
  TORCH_CHECK(a_in.dim() == 2 && a_in.scalar_type() == x_in.scalar_type() && a_in.device() == x_in.device(), who,
              ": values must be 2-D with the positions' dtype and device");
  call.a = a_in.contiguous();
  call.c = a_in.size(1);
  if (scene_in.has_value() && scene_in->defined()) {
    TORCH_CHECK(scene_in->dim() == 1 && scene_in->size(0) == call.n && scene_in->scalar_type() == at::kLong &&
                    scene_in->device() == x_in.device(),
                who, ": scene must be (N,) int64 on the positions' device");
    call.scene = scene_in->contiguous();
  }
  if (call.op == kGather) {
    call.m = a_in.size(0);
    TORCH_CHECK(call.m % cells == 0, who, ": the field must have scenes * cells rows");
    call.out = at::empty({call.n, call.c}, x_in.options());
  } else if (call.op == kScatter) {
    TORCH_CHECK(a_in.size(0) == call.n, who, ": values must have one row per particle");
    TORCH_CHECK(size >= 0 && size % cells == 0, who, ": the grid must have scenes * cells rows");
    call.m = size;
    call.out = at::empty({size, call.c}, x_in.options());
  } else if (call.op == kCellMoments) {
    TORCH_CHECK(a_in.size(0) == call.n && a_in.size(1) == 1, who, ": the activity must be (N, 1)");
    TORCH_CHECK(size >= 0 && size % cells == 0, who, ": the grid must have scenes * cells rows");
    call.m = size;
    call.c = 1 + call.dim * call.dim;  // output channels: count, then the covariance row-major
    call.out = at::empty({size, call.c}, x_in.options());
  } else {
    TORCH_CHECK(a_in.size(0) == call.n, who, ": per-particle values must have one row per particle");
    TORCH_CHECK(b_in.has_value() && b_in->defined() && b_in->dim() == 2 && b_in->size(1) == call.c &&
                    b_in->scalar_type() == x_in.scalar_type() && b_in->device() == x_in.device(),
                who, ": the grid values must be (M, C) with the positions' dtype and device");
    TORCH_CHECK(b_in->size(0) % cells == 0, who, ": the grid must have scenes * cells rows");
    call.b = b_in->contiguous();
    call.m = b_in->size(0);
    call.out = at::empty({call.n, call.dim}, x_in.options());
  }
  return call;
}

template <typename T>
Args<T> make_args(const GridCall& call, at::ArrayRef<double> origin, double cell_size, at::ArrayRef<int64_t> shape,
                  at::ArrayRef<int64_t> periodic) {
  Args<T> a;
  a.x = call.x.data_ptr<T>();
  a.scene = call.scene.defined() ? call.scene.data_ptr<int64_t>() : nullptr;
  a.a = call.a.data_ptr<T>();
  a.b = call.b.defined() ? call.b.data_ptr<T>() : nullptr;
  a.out = call.out.data_ptr<T>();
  a.n = call.n;
  a.c = call.c;
  a.cell = static_cast<T>(cell_size);
  int64_t cells = 1;
  for (int64_t d = call.dim - 1; d >= 0; --d) {
    a.stride[d] = cells;
    cells *= shape[d];
  }
  a.num_cells = cells;
  for (int64_t d = 0; d < call.dim; ++d) {
    a.origin[d] = static_cast<T>(origin[d]);
    a.shape[d] = shape[d];
    a.wraps[d] = periodic[d] != 0;
  }
  return a;
}

}  // namespace torchsph_grid

// Fused SPH pair sums: the per-row work shared by the CPU (pairs_cpu.cpp) and CUDA
// (pairs_cuda.cu) kernels. Each row function reads one query's neighbours from the table
// (index (N, K) sorted ascending, padded with the sentinel Ns; count (N,) the true count,
// looped to min(count, K)), computes the displacement (minimum image on periodic axes,
// the rule of torchsph/spatial/box.py), the distance and the kernel values in registers,
// and writes that row's outputs only: nothing is stored per pair, no two rows write the
// same element (no atomics, deterministic).
//
// Kernels (torchsph/sph/kernels.py; the normalisations come from Python as parameters so
// that both sides round them alike):
//   spiky value   W(r)  = c_s (h - r)^3                 (density, from r2; r = sqrt(r2))
//   poly6 value   W(r2) = c_6 (h^2 - r2)^3              (density option)
//   spiky grad    dW    = f(r) d,  f = -3 c_s (h - r)^2 / r   (pressure, shifting)
//   its Hessian   H u   = f u + (f'(r) / r) (d . u) d,  f'/r = 3 c_s (h^2 - r^2) / r^3
//   visc. Lapl.   L(r)  = c_v (h - r)                   (viscosity)
// all zero for r >= h. Distances of the gradient kernels use the torch reference's
// safe_norm (r = 0 when r2 <= 1e-24, where gradients are defined as zero); the spiky
// density value takes r = sqrt(r2) for r2 > 0, as spiky_from_squared.
//
// (On the CPU the forward fluid sums take each pair once instead, pairs_symmetric.h.)
//
// Backward rows of the fluid ops use that the fluid-fluid table is symmetric (j is in
// row i exactly when i is in row j): a source's adjoint is then a sum over its own row,
// e.g. d/dm_k of sum_i g_i rho_i is sum_{j in row k} g_j W_kj.
#pragma once

#include <cmath>
#include <cstdint>

#if defined(__CUDACC__)
#define SPH_HD __host__ __device__ __forceinline__
#else
// Forced: GCC's inliner otherwise leaves the kernel and displacement helpers as calls inside
// the pair loop (the many row functions of run_row exceed its budget), which costs about 3x.
#define SPH_HD inline __attribute__((always_inline))
#endif

namespace torchsph_pairs {

// Op codes: which row function a launch runs (same numbers in torchsph/ops/pairs.py).
enum Op : int {
  kDensityFluid = 0,
  kDensityBoundary = 1,
  kViscosity = 2,
  kPressureFluid = 3,
  kPressureBoundary = 4,
  kShifting = 5,
  kFieldGradient = 6,
  kWeightedDisplacement = 7,
  kBackward = 10,  // a backward op's code is its forward op's plus kBackward
  kDensityFluidBackward = 10,
  kDensityBoundaryBackward = 11,
  kViscosityBackward = 12,
  kPressureFluidBackward = 13,
  kPressureBoundaryBackward = 14,
  kShiftingBackward = 15,
  kFieldGradientBackward = 16,
  kWeightedDisplacementBackward = 17,
};

// Everything a row needs: geometry, parameters, per-particle inputs, outputs (raw
// pointers into contiguous tensors; unused ones are null).
template <typename T>
struct Args {
  const T* xq = nullptr;  // (N, D) query positions, m
  const T* xs = nullptr;  // (Ns, D) source positions, m (== xq for fluid ops)
  const int32_t* index = nullptr;  // (N, K)
  const int32_t* count = nullptr;  // (N,)
  int64_t n = 0, K = 0, ns = 0;
  T h = 0, h2 = 0;              // support radius (m) and h^2 rounded from float64
  T c_density = 0;              // density kernel normalisation (spiky or poly6)
  T c_spiky = 0;                // spiky normalisation c_s (gradients)
  T c_visc = 0;                 // viscosity Laplacian normalisation c_v
  int kernel = 0;               // density kernel: 0 spiky (from r2), 1 poly6
  T w_dx = 1, tensile_r = 0;    // shifting: W(dx) and anti-clumping R
  int tensile_n = 4;            // shifting: exponent n
  T len[3] = {0, 0, 0}, half[3] = {0, 0, 0};  // periods (0 = open axis) and halves
  bool periodic = false;  // any period > 0: the open box tests one flag per pair, not D periods
  const T* m = nullptr;    // (Ns,) source masses, kg
  const T* q = nullptr;    // (N,) p / rho^2
  const T* v = nullptr;    // (N, D) velocities (the field of the field gradient)
  const T* vol = nullptr;  // (N,) volumes (the weights of the field gradient and displacement)
  const T* g = nullptr;    // grad of the forward output: (N,), (N, D), (N, D, D) or (N, D + 1)
  T* out0 = nullptr;
  T* out1 = nullptr;
  T* out2 = nullptr;
};

template <typename T>
SPH_HD T sph_sqrt(T x) {
#if defined(__CUDA_ARCH__)
  return sqrt(x);
#else
  return std::sqrt(x);
#endif
}

// d = x_i - x_j (minimum image, the shift rule applied twice), returns |d|^2 added left to right.
template <typename T, int D>
SPH_HD T displacement(const Args<T>& a, int64_t i, int64_t j, T* d) {
  T r2 = 0;
#pragma unroll
  for (int c = 0; c < D; ++c) {
    T dc = a.xq[i * D + c] - a.xs[j * D + c];
    if (a.periodic && a.len[c] > 0) {
#pragma unroll
      for (int rep = 0; rep < 2; ++rep) {
        if (dc > a.half[c]) {
          dc = dc - a.len[c];
        } else if (dc < -a.half[c]) {
          dc = dc + a.len[c];
        }
      }
    }
    d[c] = dc;
    r2 = c == 0 ? dc * dc : r2 + dc * dc;
  }
  return r2;
}

// Distance of the gradient kernels (torch reference safe_norm): 0 for r2 <= 1e-24.
template <typename T>
SPH_HD T safe_r(T r2) {
  return r2 > T(1e-24) ? sph_sqrt(r2) : T(0);
}

// Density kernel value and its gradient factor (grad_i W = gf * d) from r2.
template <typename T>
SPH_HD void density_kernel(const Args<T>& a, T r2, T& w, T& gf) {
  if (a.kernel == 1) {  // poly6
    const T t = a.h2 - r2;
    if (t > 0) {
      w = a.c_density * t * t * t;
      gf = T(-6) * a.c_density * t * t;
    } else {
      w = gf = 0;
    }
    return;
  }
  const T r = r2 > 0 ? sph_sqrt(r2) : T(0);
  const T t = a.h - r;
  if (t > 0) {
    w = a.c_density * t * t * t;
    gf = r2 > 0 ? T(-3) * a.c_density * t * t / r : T(0);
  } else {
    w = gf = 0;
  }
}

// Spiky gradient factor f (grad_i W = f d) and Hessian factor f'/r at distance r (safe_r).
template <typename T>
SPH_HD void spiky_gradient(const Args<T>& a, T r, T& f, T& fr) {
  const T t = a.h - r;
  if (r > 0 && t > 0) {
    const T inv_r = T(1) / r;
    f = T(-3) * a.c_spiky * t * t * inv_r;
    fr = T(3) * a.c_spiky * t * (a.h + r) * inv_r * inv_r * inv_r;
  } else {
    f = fr = 0;
  }
}

// Loop over the valid slots of row i: body(j) for each real neighbour.
template <typename T, typename F>
SPH_HD void for_neighbors(const Args<T>& a, int64_t i, F&& body) {
  const int64_t c = a.count[i];
  const int64_t n = c < a.K ? c : a.K;
  const int32_t* row = a.index + i * a.K;
  for (int64_t k = 0; k < n; ++k) {
    const int64_t j = row[k];
    if (static_cast<uint64_t>(j) >= static_cast<uint64_t>(a.ns)) continue;  // j < 0 or j >= Ns: one compare
    body(j);
  }
}

// rho_i = sum_j m_j W(r_ij)  (fluid and boundary).
template <typename T, int D>
SPH_HD void density_row(const Args<T>& a, int64_t i) {
  T acc = 0;
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], w, gf;
    density_kernel(a, displacement<T, D>(a, i, j, d), w, gf);
    acc += a.m[j] * w;
  });
  a.out0[i] = acc;
}

// Fluid: grad_x_i = sum_j (g_i m_j + g_j m_i) gf_ij d_ij, grad_m_i = sum_j g_j W_ij.
// Boundary (out1 null): grad_x_i = g_i sum_b m_b gf_ib d_ib.
template <typename T, int D, bool Fluid>
SPH_HD void density_backward_row(const Args<T>& a, int64_t i) {
  T gx[D] = {};
  T gm = 0;
  const T gi = a.g[i];
  const T mi = Fluid ? a.m[i] : T(0);
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], w, gf;
    density_kernel(a, displacement<T, D>(a, i, j, d), w, gf);
    const T s = Fluid ? (gi * a.m[j] + a.g[j] * mi) * gf : gi * a.m[j] * gf;
#pragma unroll
    for (int c = 0; c < D; ++c) gx[c] += s * d[c];
    if (Fluid) gm += a.g[j] * w;
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = gx[c];
  if (Fluid) a.out1[i] = gm;
}

// a_i = sum_j V_j (v_j - v_i) L(r_ij).
template <typename T, int D>
SPH_HD void viscosity_row(const Args<T>& a, int64_t i) {
  T acc[D] = {};
  for_neighbors(a, i, [&](int64_t j) {
    T d[D];
    const T r = safe_r(displacement<T, D>(a, i, j, d));
    const T t = a.h - r;
    if (t <= 0) return;
    const T s = a.vol[j] * a.c_visc * t;
#pragma unroll
    for (int c = 0; c < D; ++c) acc[c] += s * (a.v[j * D + c] - a.v[i * D + c]);
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = acc[c];
}

// grad_v_i = sum_j L_ij (V_i G_j - V_j G_i); grad_V_i = sum_j L_ij (v_i - v_j) . G_j;
// grad_x_i = sum_j (v_j - v_i) . (V_j G_i - V_i G_j) L'(r) d_ij / r, L' = -c_v.
template <typename T, int D>
SPH_HD void viscosity_backward_row(const Args<T>& a, int64_t i) {
  T gx[D] = {}, gv[D] = {};
  T gvol = 0;
  const T vi = a.vol[i];
  for_neighbors(a, i, [&](int64_t j) {
    T d[D];
    const T r = safe_r(displacement<T, D>(a, i, j, d));
    const T t = a.h - r;
    if (t <= 0) return;
    const T lap = a.c_visc * t;
    const T vj = a.vol[j];
    T dvg = 0, dvg_j = 0;
#pragma unroll
    for (int c = 0; c < D; ++c) {
      const T dv = a.v[j * D + c] - a.v[i * D + c];
      const T gic = a.g[i * D + c], gjc = a.g[j * D + c];
      gv[c] += lap * (vi * gjc - vj * gic);
      dvg += dv * (vj * gic - vi * gjc);
      dvg_j += dv * gjc;
    }
    gvol -= lap * dvg_j;
    if (r > 0) {
      const T s = -a.c_visc * dvg / r;
#pragma unroll
      for (int c = 0; c < D; ++c) gx[c] += s * d[c];
    }
  });
#pragma unroll
  for (int c = 0; c < D; ++c) {
    a.out0[i * D + c] = gx[c];
    a.out1[i * D + c] = gv[c];
  }
  a.out2[i] = gvol;
}

// Fluid: a_i = -sum_j m_j (q_i + q_j) gradW_ij; boundary: a_i = -q_i sum_b m_b gradW_ib.
template <typename T, int D, bool Fluid>
SPH_HD void pressure_row(const Args<T>& a, int64_t i) {
  T acc[D] = {};
  const T qi = a.q[i];
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], f, fr;
    spiky_gradient(a, safe_r(displacement<T, D>(a, i, j, d)), f, fr);
    const T s = Fluid ? a.m[j] * (qi + a.q[j]) * f : a.m[j] * qi * f;
#pragma unroll
    for (int c = 0; c < D; ++c) acc[c] -= s * d[c];
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = acc[c];
}

// Fluid: grad_q_i = sum_j gradW_ij . (m_i G_j - m_j G_i); grad_m_i = sum_j (q_i + q_j) G_j . gradW_ij;
//        grad_x_i = -sum_j (q_i + q_j) H_ij (m_j G_i - m_i G_j).
// Boundary: grad_q_i = -sum_b m_b G_i . gradW_ib; grad_x_i = -q_i sum_b m_b H_ib G_i.
// Outputs: out0 grad_x (N, D), out1 grad_q (N,), out2 grad_m (N,) (fluid only).
template <typename T, int D, bool Fluid>
SPH_HD void pressure_backward_row(const Args<T>& a, int64_t i) {
  T gx[D] = {};
  T gq = 0, gm = 0;
  const T qi = a.q[i];
  const T mi = Fluid ? a.m[i] : T(0);
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], f, fr;
    spiky_gradient(a, safe_r(displacement<T, D>(a, i, j, d)), f, fr);
    if (f == 0 && fr == 0) return;
    const T mj = a.m[j];
    // u = m_j G_i - m_i G_j (boundary: m_b G_i); H u = f u + fr (d . u) d.
    T u[D];
    T du = 0, dgj = 0;
#pragma unroll
    for (int c = 0; c < D; ++c) {
      const T gjc = Fluid ? a.g[j * D + c] : T(0);
      u[c] = mj * a.g[i * D + c] - mi * gjc;
      du += d[c] * u[c];
      dgj += d[c] * gjc;
    }
    const T qs = Fluid ? qi + a.q[j] : qi;
#pragma unroll
    for (int c = 0; c < D; ++c) gx[c] -= qs * (f * u[c] + fr * du * d[c]);
    gq -= f * du;  // gradW . (m_i G_j - m_j G_i) = -f (d . u)
    if (Fluid) gm += qs * f * dgj;
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = gx[c];
  a.out1[i] = gq;
  if (Fluid) a.out2[i] = gm;
}

// Shifting weight phi = 1 + R (W / W(dx))^n and dphi/dr / (f r)... returned as the factor
// p = R n ratio^(n-1) / W(dx), so that grad phi = p f d (W'(r) = f r).
template <typename T>
SPH_HD void shifting_weight(const Args<T>& a, T r, T& phi, T& p) {
  const T t = a.h - r;
  const T w = t > 0 ? a.c_spiky * t * t * t : T(0);
  const T ratio = w / a.w_dx;
  T pow_n1 = 1;
  for (int e = 1; e < a.tensile_n; ++e) pow_n1 *= ratio;
  const T pow_n = a.tensile_n > 0 ? pow_n1 * ratio : T(1);
  phi = T(1) + a.tensile_r * pow_n;
  p = a.tensile_n > 0 ? a.tensile_r * T(a.tensile_n) * pow_n1 / a.w_dx : T(0);
}

// a_i = sum_j V_j phi(r_ij) gradW_ij (Lind et al. 2012 concentration gradient).
template <typename T, int D>
SPH_HD void shifting_row(const Args<T>& a, int64_t i) {
  T acc[D] = {};
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], f, fr, phi, p;
    const T r = safe_r(displacement<T, D>(a, i, j, d));
    spiky_gradient(a, r, f, fr);
    if (f == 0) return;
    shifting_weight(a, r, phi, p);
    const T s = a.vol[j] * phi * f;
#pragma unroll
    for (int c = 0; c < D; ++c) acc[c] += s * d[c];
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = acc[c];
}

// grad_V_i = -sum_j phi_ij G_j . gradW_ij; grad_x_i = sum_j J_ij (V_j G_i - V_i G_j) with
// J u = phi f u + (phi f'/r + p f^2) (d . u) d.
template <typename T, int D>
SPH_HD void shifting_backward_row(const Args<T>& a, int64_t i) {
  T gx[D] = {};
  T gvol = 0;
  const T vi = a.vol[i];
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], f, fr, phi, p;
    const T r = safe_r(displacement<T, D>(a, i, j, d));
    spiky_gradient(a, r, f, fr);
    if (f == 0 && fr == 0) return;
    shifting_weight(a, r, phi, p);
    const T vj = a.vol[j];
    T u[D];
    T du = 0, dgj = 0;
#pragma unroll
    for (int c = 0; c < D; ++c) {
      const T gjc = a.g[j * D + c];
      u[c] = vj * a.g[i * D + c] - vi * gjc;
      du += d[c] * u[c];
      dgj += d[c] * gjc;
    }
    const T radial = phi * fr + p * f * f;
#pragma unroll
    for (int c = 0; c < D; ++c) gx[c] += phi * f * u[c] + radial * du * d[c];
    gvol -= phi * f * dgj;
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = gx[c];
  a.out1[i] = gvol;
}

// G_i[a][c] = sum_j w_j gradW_ij[a] (f_j - f_i)[c] (w = vol, f = v): the SPH gradient of a field.
template <typename T, int D>
SPH_HD void field_gradient_row(const Args<T>& a, int64_t i) {
  T acc[D][D] = {};
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], f, fr;
    spiky_gradient(a, safe_r(displacement<T, D>(a, i, j, d)), f, fr);
    if (f == 0) return;
    const T s = a.vol[j] * f;
#pragma unroll
    for (int r = 0; r < D; ++r) {
#pragma unroll
      for (int c = 0; c < D; ++c) acc[r][c] += s * d[r] * (a.v[j * D + c] - a.v[i * D + c]);
    }
  });
#pragma unroll
  for (int r = 0; r < D; ++r) {
#pragma unroll
    for (int c = 0; c < D; ++c) a.out0[(i * D + r) * D + c] = acc[r][c];
  }
}

// With the incoming gradient Gamma (N, D, D), B_ij[a][c] = w_j Gamma_i[a][c] + w_i Gamma_j[a][c]:
// grad_f_i[c] = -sum_j gradW_ij[a] B_ij[a][c];  grad_w_i = sum_j gradW_ij[a] (f_j - f_i)[c] Gamma_j[a][c];
// grad_x_i = sum_j H_ij u_ij with u_ij[a] = sum_c (f_j - f_i)[c] B_ij[a][c].
// Outputs: out0 grad_x (N, D), out1 grad_f (N, D), out2 grad_w (N,).
template <typename T, int D>
SPH_HD void field_gradient_backward_row(const Args<T>& a, int64_t i) {
  T gx[D] = {}, gf[D] = {};
  T gw = 0;
  const T wi = a.vol[i];
  const T* gi = a.g + i * D * D;
  for_neighbors(a, i, [&](int64_t j) {
    T d[D], f, fr;
    spiky_gradient(a, safe_r(displacement<T, D>(a, i, j, d)), f, fr);
    if (f == 0 && fr == 0) return;
    const T wj = a.vol[j];
    const T* gj = a.g + j * D * D;
    T df[D], u[D];
#pragma unroll
    for (int c = 0; c < D; ++c) df[c] = a.v[j * D + c] - a.v[i * D + c];
    T du = 0;
#pragma unroll
    for (int r = 0; r < D; ++r) {
      u[r] = 0;
#pragma unroll
      for (int c = 0; c < D; ++c) {
        const T b = wj * gi[r * D + c] + wi * gj[r * D + c];
        gf[c] -= f * d[r] * b;
        gw += f * d[r] * df[c] * gj[r * D + c];
        u[r] += df[c] * b;
      }
      du += d[r] * u[r];
    }
#pragma unroll
    for (int r = 0; r < D; ++r) gx[r] += f * u[r] + fr * du * d[r];
  });
#pragma unroll
  for (int c = 0; c < D; ++c) {
    a.out0[i * D + c] = gx[c];
    a.out1[i * D + c] = gf[c];
  }
  a.out2[i] = gw;
}

// out0 (N, D + 1): [sum_j w_j x_ij, sum_j w_j] over the whole row (no kernel; w = vol).
template <typename T, int D>
SPH_HD void weighted_displacement_row(const Args<T>& a, int64_t i) {
  T acc[D + 1] = {};
  for_neighbors(a, i, [&](int64_t j) {
    T d[D];
    displacement<T, D>(a, i, j, d);
    const T w = a.vol[j];
#pragma unroll
    for (int c = 0; c < D; ++c) acc[c] += w * d[c];
    acc[D] += w;
  });
#pragma unroll
  for (int c = 0; c <= D; ++c) a.out0[i * (D + 1) + c] = acc[c];
}

// Gamma (N, D + 1) = [Gd, Gs]: grad_x_i = sum_j (w_j Gd_i - w_i Gd_j);
// grad_w_i = sum_j (Gs_j - x_ij . Gd_j). Outputs: out0 grad_x (N, D), out1 grad_w (N,).
template <typename T, int D>
SPH_HD void weighted_displacement_backward_row(const Args<T>& a, int64_t i) {
  T gx[D] = {};
  T gw = 0;
  const T wi = a.vol[i];
  const T* gi = a.g + i * (D + 1);
  for_neighbors(a, i, [&](int64_t j) {
    T d[D];
    displacement<T, D>(a, i, j, d);
    const T wj = a.vol[j];
    const T* gj = a.g + j * (D + 1);
    gw += gj[D];
#pragma unroll
    for (int c = 0; c < D; ++c) {
      gx[c] += wj * gi[c] - wi * gj[c];
      gw -= d[c] * gj[c];
    }
  });
#pragma unroll
  for (int c = 0; c < D; ++c) a.out0[i * D + c] = gx[c];
  a.out1[i] = gw;
}

// One row of op `op`.
template <typename T, int D>
SPH_HD void run_row(int op, const Args<T>& a, int64_t i) {
  switch (op) {
    case kDensityFluid:
    case kDensityBoundary:
      density_row<T, D>(a, i);
      break;
    case kViscosity:
      viscosity_row<T, D>(a, i);
      break;
    case kPressureFluid:
      pressure_row<T, D, true>(a, i);
      break;
    case kPressureBoundary:
      pressure_row<T, D, false>(a, i);
      break;
    case kShifting:
      shifting_row<T, D>(a, i);
      break;
    case kFieldGradient:
      field_gradient_row<T, D>(a, i);
      break;
    case kWeightedDisplacement:
      weighted_displacement_row<T, D>(a, i);
      break;
    case kDensityFluidBackward:
      density_backward_row<T, D, true>(a, i);
      break;
    case kDensityBoundaryBackward:
      density_backward_row<T, D, false>(a, i);
      break;
    case kViscosityBackward:
      viscosity_backward_row<T, D>(a, i);
      break;
    case kPressureFluidBackward:
      pressure_backward_row<T, D, true>(a, i);
      break;
    case kPressureBoundaryBackward:
      pressure_backward_row<T, D, false>(a, i);
      break;
    case kShiftingBackward:
      shifting_backward_row<T, D>(a, i);
      break;
    case kFieldGradientBackward:
      field_gradient_backward_row<T, D>(a, i);
      break;
    case kWeightedDisplacementBackward:
      weighted_displacement_backward_row<T, D>(a, i);
      break;
    default:
      break;
  }
}

// Whether `op` is known, and the shapes of its outputs: for each of out0..out2, 0 = none,
// 1 = (N,), 2 = (N, D), 3 = (N, D, D), 4 = (N, D + 1).
inline bool output_kinds(int op, int kinds[3]) {
  kinds[0] = kinds[1] = kinds[2] = 0;
  switch (op) {
    case kDensityFluid:
    case kDensityBoundary:
      kinds[0] = 1;
      return true;
    case kViscosity:
    case kPressureFluid:
    case kPressureBoundary:
    case kShifting:
    case kDensityBoundaryBackward:
      kinds[0] = 2;
      return true;
    case kFieldGradient:
      kinds[0] = 3;
      return true;
    case kWeightedDisplacement:
      kinds[0] = 4;
      return true;
    case kDensityFluidBackward:
    case kShiftingBackward:
    case kPressureBoundaryBackward:
    case kWeightedDisplacementBackward:
      kinds[0] = 2;
      kinds[1] = 1;
      return true;
    case kViscosityBackward:
    case kFieldGradientBackward:
      kinds[0] = 2;
      kinds[1] = 2;
      kinds[2] = 1;
      return true;
    case kPressureFluidBackward:
      kinds[0] = 2;
      kinds[1] = 1;
      kinds[2] = 1;
      return true;
    default:
      return false;
  }
}

}  // namespace torchsph_pairs

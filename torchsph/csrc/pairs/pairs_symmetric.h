// The CPU forward of the fluid sums (queries = sources: density, pressure acceleration,
// viscosity, the shifting concentration gradient, the field gradient, the weighted
// displacement): every unordered pair once. A fluid-fluid table is symmetric (j is in row i
// exactly when i is in row j; the backward rows rely on the same fact), and each of these
// terms is symmetric or antisymmetric in (i, j), so the pair {i, j} is evaluated from the
// row of the smaller index and added to both rows: half the distances, square roots and
// kernel values of the row-by-row sum (torchsph_pairs::run_row), at the price of writes to
// other rows.
//
// Those writes go to a per-thread sum buffer (the caller's: thread 0 writes the output
// itself), which the caller adds up in thread order after the threads have joined. So the
// result is deterministic for a given thread count, and agrees with the row-by-row sums (and
// the torch reference) to rounding; across thread counts it can differ in the last bits.
// CUDA keeps the row-by-row kernels (this scheme would need atomics there).
#pragma once

#include <cstdint>

#include "pairs/sph_kernels.h"

namespace torchsph_pairs {

// Rows [b, e): pair(i, j, acc, mirror) adds the pair's term to row i's accumulator `acc`
// (C values) and, for j != i, its mirror image to `mirror` (row j of `sums`, C values); the
// self pair j == i gets mirror == nullptr. Row i's accumulator is then added to sums[i].
template <typename T, int C, typename F>
inline void symmetric_rows(const Args<T>& a, int64_t b, int64_t e, T* sums, F&& pair) {
  for (int64_t i = b; i < e; ++i) {
    T acc[C] = {};
    const int64_t count = a.count[i] < a.K ? a.count[i] : a.K;
    const int32_t* row = a.index + i * a.K;
    for (int64_t k = 0; k < count; ++k) {
      const int64_t j = row[k];
      if (j < i || j >= a.ns) continue;  // j < i: counted from row j (and a sentinel or bad index)
      pair(i, j, acc, j == i ? nullptr : sums + j * C);
    }
    for (int c = 0; c < C; ++c) sums[i * C + c] += acc[c];
  }
}

// rho_i = sum_j m_j W_ij: W is symmetric.
template <typename T, int D>
inline void density_symmetric(const Args<T>& a, int64_t b, int64_t e, T* sums) {
  symmetric_rows<T, 1>(a, b, e, sums, [&](int64_t i, int64_t j, T* acc, T* mirror) {
    T d[D], w, gf;
    density_kernel(a, displacement<T, D>(a, i, j, d), w, gf);
    acc[0] += a.m[j] * w;
    if (mirror) mirror[0] += a.m[i] * w;
  });
}

// a_i = -sum_j m_j (q_i + q_j) grad_i W_ij: grad_i W_ij = -grad_j W_ji.
template <typename T, int D>
inline void pressure_symmetric(const Args<T>& a, int64_t b, int64_t e, T* sums) {
  symmetric_rows<T, D>(a, b, e, sums, [&](int64_t i, int64_t j, T* acc, T* mirror) {
    T d[D], f, fr;
    spiky_gradient(a, safe_r(displacement<T, D>(a, i, j, d)), f, fr);
    const T g = (a.q[i] + a.q[j]) * f;
    const T si = a.m[j] * g;
    for (int c = 0; c < D; ++c) acc[c] -= si * d[c];
    if (mirror) {
      const T sj = a.m[i] * g;
      for (int c = 0; c < D; ++c) mirror[c] += sj * d[c];
    }
  });
}

// a_i = sum_j V_j (v_j - v_i) L(r_ij): L is symmetric, v_j - v_i antisymmetric.
template <typename T, int D>
inline void viscosity_symmetric(const Args<T>& a, int64_t b, int64_t e, T* sums) {
  symmetric_rows<T, D>(a, b, e, sums, [&](int64_t i, int64_t j, T* acc, T* mirror) {
    if (!mirror) return;  // the self pair adds v_i - v_i = 0
    T d[D];
    const T t = a.h - safe_r(displacement<T, D>(a, i, j, d));
    if (t <= 0) return;
    const T lap = a.c_visc * t;
    const T si = a.vol[j] * lap, sj = a.vol[i] * lap;
    for (int c = 0; c < D; ++c) {
      const T dv = a.v[j * D + c] - a.v[i * D + c];
      acc[c] += si * dv;
      mirror[c] -= sj * dv;
    }
  });
}

// a_i = sum_j V_j phi(r_ij) grad_i W_ij (Lind et al. 2012 concentration gradient): phi is
// symmetric, the gradient antisymmetric; the self pair has no gradient.
template <typename T, int D>
inline void shifting_symmetric(const Args<T>& a, int64_t b, int64_t e, T* sums) {
  symmetric_rows<T, D>(a, b, e, sums, [&](int64_t i, int64_t j, T* acc, T* mirror) {
    if (!mirror) return;
    T d[D], f, fr, phi, p;
    const T r = safe_r(displacement<T, D>(a, i, j, d));
    spiky_gradient(a, r, f, fr);
    if (f == 0) return;
    shifting_weight(a, r, phi, p);
    const T pf = phi * f;
    const T si = a.vol[j] * pf, sj = a.vol[i] * pf;
    for (int c = 0; c < D; ++c) {
      acc[c] += si * d[c];
      mirror[c] -= sj * d[c];
    }
  });
}

// G_i[r][c] = sum_j w_j grad_i W_ij[r] (f_j - f_i)[c]: the gradient and the difference are
// both antisymmetric, so the mirror term has the same sign; the self pair adds zero.
template <typename T, int D>
inline void field_gradient_symmetric(const Args<T>& a, int64_t b, int64_t e, T* sums) {
  symmetric_rows<T, D * D>(a, b, e, sums, [&](int64_t i, int64_t j, T* acc, T* mirror) {
    if (!mirror) return;
    T d[D], f, fr, df[D];
    spiky_gradient(a, safe_r(displacement<T, D>(a, i, j, d)), f, fr);
    if (f == 0) return;
    for (int c = 0; c < D; ++c) df[c] = a.v[j * D + c] - a.v[i * D + c];
    const T si = a.vol[j] * f, sj = a.vol[i] * f;
    for (int r = 0; r < D; ++r) {
      for (int c = 0; c < D; ++c) {
        const T g = d[r] * df[c];
        acc[r * D + c] += si * g;
        mirror[r * D + c] += sj * g;
      }
    }
  });
}

// [sum_j w_j x_ij, sum_j w_j]: x_ij is antisymmetric; the self pair adds w_i to the weights.
template <typename T, int D>
inline void weighted_displacement_symmetric(const Args<T>& a, int64_t b, int64_t e, T* sums) {
  symmetric_rows<T, D + 1>(a, b, e, sums, [&](int64_t i, int64_t j, T* acc, T* mirror) {
    const T wj = a.vol[j];
    acc[D] += wj;
    if (!mirror) return;
    T d[D];
    displacement<T, D>(a, i, j, d);
    const T wi = a.vol[i];
    for (int c = 0; c < D; ++c) {
      acc[c] += wj * d[c];
      mirror[c] -= wi * d[c];
    }
    mirror[D] += wi;
  });
}

// Whether op `op` has a symmetric form here (run_symmetric runs it).
inline bool has_symmetric_form(int op) {
  return op == kDensityFluid || op == kPressureFluid || op == kViscosity || op == kShifting ||
         op == kFieldGradient || op == kWeightedDisplacement;
}

// Rows [b, e) of op `op` (has_symmetric_form) into `sums`, laid out as the op's output.
template <typename T, int D>
inline void run_symmetric(int op, const Args<T>& a, int64_t b, int64_t e, T* sums) {
  switch (op) {
    case kDensityFluid:
      return density_symmetric<T, D>(a, b, e, sums);
    case kPressureFluid:
      return pressure_symmetric<T, D>(a, b, e, sums);
    case kViscosity:
      return viscosity_symmetric<T, D>(a, b, e, sums);
    case kShifting:
      return shifting_symmetric<T, D>(a, b, e, sums);
    case kFieldGradient:
      return field_gradient_symmetric<T, D>(a, b, e, sums);
    case kWeightedDisplacement:
      return weighted_displacement_symmetric<T, D>(a, b, e, sums);
    default:
      return;
  }
}

}  // namespace torchsph_pairs

// The per-(ray, kernel) maths of the renderer contract (docs/renderer.md) and its
// vector-Jacobian products, written once for the CPU (g++) and CUDA (nvcc) backends.
//
// Notation (docs/renderer.md): ray direction d (unit), kernel centre mu, symmetric precision A.
//   s = d^T A d,  l = mu^T A d / s,  r = mu - l d,  q = r^T A r
// q is evaluated at the closest point r rather than as mu^T A mu - m^2/s: the two are equal, but
// the second cancels catastrophically in float32 for far kernels (mu^T A mu ~ 5e6 for a kernel
// at 35 m with A = 4000 I, against q ~ 1..23). The same choice makes the gradients short:
//   dl/dmu = A d / s            dl/dA = sym(r d^T) / s      (sym(X) = (X + X^T) / 2)
//   dq/dmu = 2 A r              dq/dA = r r^T               (envelope theorem: dq/dl = 0)
//   ds/dA  = d d^T
// so the VJP of one (ray, kernel) pair is  g_mu = A v  with  v = (g_l / s) d + 2 g_q r,  and
//   g_A = g_s d d^T + (g_l / s) sym(r d^T) + g_q r r^T.
// Because A is constant per kernel, backends accumulate v (3) and g_A (6) per kernel over all
// its pixels and apply A once at the end.
#pragma once

#include <math.h>

#include "../common/macros.h"

namespace nbf {

template <typename T>
struct Vec3 {
  T x, y, z;
};

// Symmetric 3x3 matrix, upper triangle.
template <typename T>
struct Sym3 {
  T xx, xy, xz, yy, yz, zz;
};

NBF_HD float nbf_exp(float x) { return expf(x); }
NBF_HD double nbf_exp(double x) { return exp(x); }
NBF_HD float nbf_erf(float x) { return erff(x); }
NBF_HD double nbf_erf(double x) { return erf(x); }
NBF_HD float nbf_sqrt(float x) { return sqrtf(x); }
NBF_HD double nbf_sqrt(double x) { return sqrt(x); }

// exp(0.5): a single kernel hit through its centre weighs exactly 1.
constexpr double kSqrtE = 1.6487212707001282;
// 1 / sqrt(pi): d/dx (1 + erf(x)) / 2 = exp(-x^2) / sqrt(pi).
constexpr double kInvSqrtPi = 0.5641895835477563;

// erf(x), skipping the special function where it rounds to +-1 in T anyway (erfc(4) = 1.5e-8 is
// under half a float32 ulp of 1, erfc(6) = 2e-17 under half a float64 ulp). Slot pairs of a
// body are mostly many standard deviations apart along the ray, so this is the common case.
template <typename T>
NBF_HD T erf_saturating(T x) {
  const T lim = sizeof(T) == 4 ? T(4) : T(6);
  return x >= lim ? T(1) : (x <= -lim ? T(-1) : nbf_erf(x));
}

// exp(-x^2) / sqrt(pi), zero where it is below 1e-15 (|x| >= 6): negligible next to the
// O(1) terms it is added to, in either precision.
template <typename T>
NBF_HD T gauss_density(T x) {
  return (x >= T(6) || x <= T(-6)) ? T(0) : nbf_exp(-x * x) * T(kInvSqrtPi);
}

// The two per-pair terms of the compositing at x = (l_m - l_j) sqrt(s_j): (1 + erf(x)) / 2
// (D[m, j] over e^{-q_j}) and, for the VJP, its derivative e^{-x^2} / sqrt(pi).
template <typename T>
struct ErfTerms {
  T half_1p_erf;
  T density;
};

// Branch-free float32 version from one exponential: for z = |x|,
//   erfc(z) ~ t (a1 + t (a2 + t (a3 + t (a4 + t a5)))) e^{-z^2},  t = 1 / (1 + p z)
// (Abramowitz & Stegun 7.1.26, |error| <= 1.5e-7 in exact arithmetic), so that (1 + erf(x)) / 2
// is erfc(z) / 2 for x < 0 (no cancellation) and 1 - erfc(z) / 2 otherwise, and e^{-z^2} serves
// the density too. The CUDA kernels use it (erff and expf are branchy and cost a second
// exponential per pair). In float32 the host build is within 3e-7 of double erf (checked in
// csrc/tests/test_render_math.cpp); the device intrinsics (__expf: 2 + floor(1.17 |x|) ulp,
// __fdividef: 2 ulp) bound it near 5e-7: far inside the 1e-4 the backends are held to.
NBF_HD ErfTerms<float> erf_terms_fast(float x) {
  const float z = fabsf(x);
#if defined(__CUDA_ARCH__)
  const float t = __fdividef(1.f, fmaf(0.3275911f, z, 1.f));
  const float ez = __expf(-z * z);
#else
  const float t = 1.f / fmaf(0.3275911f, z, 1.f);
  const float ez = expf(-z * z);
#endif
  const float poly = t * fmaf(t, fmaf(t, fmaf(t, fmaf(t, 1.061405429f, -1.453152027f), 1.421413741f), -0.284496736f),
                              0.254829592f);
  const float half_erfc = 0.5f * poly * ez;
  return {x < 0.f ? half_erfc : 1.f - half_erfc, ez * float(kInvSqrtPi)};
}

// What the compositing uses: the fast form in CUDA float32 code, erf / exp elsewhere (the CPU
// backend and float64).
template <typename T>
NBF_HD ErfTerms<T> erf_terms(T x) {
#if defined(__CUDA_ARCH__)
  if constexpr (sizeof(T) == 4) return erf_terms_fast(x);
#endif
  return {T(0.5) * (T(1) + erf_saturating(x)), gauss_density(x)};
}

template <typename T>
NBF_HD bool is_finite(T v) {
  return (v - v) == T(0);  // false for NaN and +-Inf
}

template <typename T>
NBF_HD Vec3<T> mul(const Sym3<T>& a, const Vec3<T>& v) {
  return {a.xx * v.x + a.xy * v.y + a.xz * v.z, a.xy * v.x + a.yy * v.y + a.yz * v.z,
          a.xz * v.x + a.yz * v.y + a.zz * v.z};
}

template <typename T>
NBF_HD T dot(const Vec3<T>& a, const Vec3<T>& b) {
  return a.x * b.x + a.y * b.y + a.z * b.z;
}

// A_sym = (P + P^T) / 2 from a row-major 3x3 P.
template <typename T>
NBF_HD Sym3<T> symmetric_part(const T* p) {
  const T h = T(0.5);
  return {p[0], h * (p[1] + p[3]), h * (p[2] + p[6]), p[4], h * (p[5] + p[7]), p[8]};
}

// A kernel may be a candidate anywhere only if mu and A are finite and A is positive definite
// (all leading principal minors > 0). The minors are formed in double whatever T is: in float32
// an ill-conditioned indefinite A can round to positive minors (and then q < 0, weights > 1),
// and every backend and the reference must decide alike.
template <typename T>
NBF_HD bool kernel_valid(const Vec3<T>& mu, const Sym3<T>& a) {
  const bool finite = is_finite(mu.x) && is_finite(mu.y) && is_finite(mu.z) && is_finite(a.xx) &&
                      is_finite(a.xy) && is_finite(a.xz) && is_finite(a.yy) && is_finite(a.yz) &&
                      is_finite(a.zz);
  if (!finite) return false;
  const double xx = a.xx, xy = a.xy, xz = a.xz, yy = a.yy, yz = a.yz, zz = a.zz;
  const double m2 = xx * yy - xy * xy;
  const double m3 = xx * (yy * zz - yz * yz) - xy * (xy * zz - yz * xz) + xz * (xy * yz - yy * xz);
  return xx > 0.0 && m2 > 0.0 && m3 > 0.0;
}

// Unit ray direction of pixel (row, col); pixel centres at integer coordinates.
template <typename T>
NBF_HD Vec3<T> pixel_ray(int row, int col, T fx, T fy, T cx, T cy) {
  const T x = (T(col) - cx) / fx, y = (T(row) - cy) / fy;
  const T inv = T(1) / nbf_sqrt(x * x + y * y + T(1));
  return {x * inv, y * inv, inv};
}

template <typename T>
struct RayKernel {
  T s, l, q;
  Vec3<T> r;
};

template <typename T>
NBF_HD RayKernel<T> eval_ray_kernel(const Vec3<T>& d, const Vec3<T>& mu, const Sym3<T>& a) {
  const Vec3<T> ad = mul(a, d);
  const T s = dot(d, ad);
  const T l = dot(mu, ad) / s;
  const Vec3<T> r = {mu.x - l * d.x, mu.y - l * d.y, mu.z - l * d.z};
  const T q = dot(r, mul(a, r));
  return {s, l, q, r};
}

// Candidate test of a valid kernel; NaN anywhere makes it false.
template <typename T>
NBF_HD bool is_candidate(const RayKernel<T>& rk, T cutoff, T near) {
  return rk.s > T(0) && rk.q < cutoff && rk.l > near;
}

// (l, index) lexicographic order of the slot selection: nearer first, ties by smaller index.
template <typename T>
NBF_HD bool slot_less(T la, int ia, T lb, int ib) {
  return la < lb || (la == lb && ia < ib);
}

// Insert (l, id) into the ascending list keys/ids[CAP]; empty entries hold (+inf, INT_MAX-like).
// Loops are over the compile-time CAP so that nvcc keeps the arrays in registers.
template <typename T, int CAP>
NBF_HD void insert_slot(T (&keys)[CAP], int (&ids)[CAP], T l, int id) {
#pragma unroll
  for (int j = CAP - 1; j > 0; --j) {
    if (slot_less(l, id, keys[j - 1], ids[j - 1])) {
      keys[j] = keys[j - 1];
      ids[j] = ids[j - 1];
    } else if (slot_less(l, id, keys[j], ids[j])) {
      keys[j] = l;
      ids[j] = id;
    }
  }
  if (slot_less(l, id, keys[0], ids[0])) {
    keys[0] = l;
    ids[0] = id;
  }
}

// ---------------------------------------------------------------------------------------------
// Compositing of the n occupied slots (ascending l):
//   D[m, j] = e^{-q_j} (1 + erf((l_m - l_j) sqrt(s_j))) / 2
//   w_m     = exp(-a sum_j D[m, j]) e^{-q_m} e^{0.5}
// ---------------------------------------------------------------------------------------------
template <typename T, int CAP>
NBF_HD void composite(int n, const T (&s)[CAP], const T (&l)[CAP], const T (&q)[CAP], T absorptivity,
                      T (&w)[CAP]) {
  T peak[CAP], root_s[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    peak[j] = j < n ? nbf_exp(-q[j]) : T(0);
    root_s[j] = j < n ? nbf_sqrt(s[j]) : T(0);
  }
#pragma unroll
  for (int m = 0; m < CAP; ++m) {
    if (m < n) {
      T depth = T(0);
#pragma unroll
      for (int j = 0; j < CAP; ++j) {
        if (j < n) depth += peak[j] * erf_terms((l[m] - l[j]) * root_s[j]).half_1p_erf;
      }
      w[m] = nbf_exp(-absorptivity * depth) * peak[m] * T(kSqrtE);
    } else {
      w[m] = T(0);
    }
  }
}

// VJP of composite: from g_w (the total cotangent of each slot weight) and the forward's w to
// the cotangents of s, l, q per slot. With h_m = dL/d(sum_j D[m,j]) = -a g_w[m] w_m and
// x = (l_m - l_j) sqrt(s_j), e = h_m e^{-q_j} e^{-x^2} / sqrt(pi):
//   g_q[m] -= g_w[m] w_m;   g_q[j] -= h_m D[m, j]
//   g_l[m] += e sqrt(s_j);  g_l[j] -= e sqrt(s_j);   g_s[j] += e (l_m - l_j) / (2 sqrt(s_j))
template <typename T, int CAP>
NBF_HD void composite_vjp(int n, const T (&s)[CAP], const T (&l)[CAP], const T (&q)[CAP], const T (&w)[CAP],
                          const T (&g_w)[CAP], T absorptivity, T (&g_s)[CAP], T (&g_l)[CAP], T (&g_q)[CAP]) {
  T peak[CAP], root_s[CAP], half_inv_root_s[CAP];  // one division per slot, not per pair
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    peak[j] = j < n ? nbf_exp(-q[j]) : T(0);
    root_s[j] = j < n ? nbf_sqrt(s[j]) : T(1);
    half_inv_root_s[j] = j < n ? T(0.5) / root_s[j] : T(0);
    g_s[j] = T(0);
    g_l[j] = T(0);
    g_q[j] = j < n ? -g_w[j] * w[j] : T(0);
  }
#pragma unroll
  for (int m = 0; m < CAP; ++m) {
    if (m < n) {
      const T h = -absorptivity * g_w[m] * w[m];
#pragma unroll
      for (int j = 0; j < CAP; ++j) {
        if (j < n) {
          const T dl = l[m] - l[j];
          const T x = dl * root_s[j];
          const ErfTerms<T> et = erf_terms(x);
          const T dmj = peak[j] * et.half_1p_erf;
          const T e = h * peak[j] * et.density;
          g_q[j] -= h * dmj;
          g_l[m] += e * root_s[j];
          g_l[j] -= e * root_s[j];
          g_s[j] += e * dl * half_inv_root_s[j];
        }
      }
    }
  }
}

// The compositing and its VJP with the per-slot state in memory ("columns": slot j of this pixel
// at [j * stride]; the CUDA tile kernels use shared-memory columns, stride kThreads) and only
// the m-side of each pair in registers. The pair loop then runs over j (not unrolled), the inner
// loop over m (unrolled over CAP, stopping at n_max): one copy of the pair code instead of
// CAP x CAP, and no j-indexed register arrays. n_max >= n is the loop bound (on CUDA the warp's
// largest n, so that the loops stay warp-uniform); registers at m >= n must hold zeros.
// The forward: from l[m] (registers) and the columns l, root_s = sqrt(s), peak = e^{-q}, the
// weights w[m] (same sums in the same order as composite).
template <typename T, int CAP>
NBF_HD void composite_columns(int n, int n_max, const T (&l)[CAP], T absorptivity, const T* lc, const T* rs,
                              const T* pk, int stride, T (&w)[CAP]) {
  T depth[CAP];
#pragma unroll
  for (int m = 0; m < CAP; ++m) depth[m] = T(0);
  for (int j = 0; j < n_max; ++j) {
    const bool jv = j < n;
    const T lj = jv ? lc[j * stride] : T(0), r = jv ? rs[j * stride] : T(1), p = jv ? pk[j * stride] : T(0);
#pragma unroll
    for (int m = 0; m < CAP; ++m) {
      if (m >= n_max) break;
      depth[m] += p * erf_terms((l[m] - lj) * r).half_1p_erf;
    }
  }
#pragma unroll
  for (int m = 0; m < CAP; ++m) w[m] = m < n ? nbf_exp(-absorptivity * depth[m]) * pk[m * stride] * T(kSqrtE) : T(0);
}

// The VJP, from l[m] and c[m] = g_w[m] w[m] (registers) and the columns lg = l, rs = root_s,
// pk = peak, which it overwrites at j < n with g_l, g_s and g_q (as composite_vjp's). Per pair
// the sums are factored: with Phi, rho the erf terms of x = (l_m - l_j) root_s_j,
//   g_q[j] = -c_j + a peak_j sum_m c_m Phi,   g_l[j] += a peak_j root_s_j sum_m c_m rho,
//   g_s[j] = -a peak_j / (2 root_s_j) sum_m c_m rho (l_m - l_j),
//   g_l[m] -= a c_m sum_j peak_j root_s_j rho.
template <typename T, int CAP>
NBF_HD void composite_vjp_columns(int n, int n_max, const T (&l)[CAP], const T (&c)[CAP], T absorptivity, T* lg,
                                  T* rs, T* pk, int stride) {
  T acc[CAP];  // sum_j peak_j root_s_j rho(m, j)
#pragma unroll
  for (int m = 0; m < CAP; ++m) acc[m] = T(0);
  for (int j = 0; j < n_max; ++j) {
    const bool jv = j < n;
    const T lj = jv ? lg[j * stride] : T(0), r = jv ? rs[j * stride] : T(1), p = jv ? pk[j * stride] : T(0);
    const T pr = p * r;
    T sum_phi = T(0), sum_rho = T(0), sum_rho_dl = T(0);
#pragma unroll
    for (int m = 0; m < CAP; ++m) {
      if (m >= n_max) break;
      const T dl = l[m] - lj;
      const ErfTerms<T> et = erf_terms(dl * r);
      sum_phi += c[m] * et.half_1p_erf;
      const T cr = c[m] * et.density;
      sum_rho += cr;
      sum_rho_dl += cr * dl;
      acc[m] += pr * et.density;
    }
    if (jv) {
      lg[j * stride] = absorptivity * pr * sum_rho;
      rs[j * stride] = -absorptivity * p * (T(0.5) / r) * sum_rho_dl;
      pk[j * stride] = absorptivity * p * sum_phi;
    }
  }
#pragma unroll
  for (int m = 0; m < CAP; ++m) {
    if (m < n) {
      lg[m * stride] -= absorptivity * c[m] * acc[m];
      pk[m * stride] -= c[m];
    }
  }
}

// Per-kernel gradient accumulator of one (ray, kernel) pair (see the header comment):
// v += (g_l / s) d + 2 g_q r;  g_a += g_s d d^T + (g_l / s) sym(r d^T) + g_q r r^T.
template <typename T>
struct KernelGrad {
  Vec3<T> v;
  Sym3<T> a;
};

template <typename T>
NBF_HD KernelGrad<T> ray_kernel_vjp(const Vec3<T>& d, const RayKernel<T>& rk, T g_s, T g_l, T g_q) {
  const T gl = g_l / rk.s, gq2 = T(2) * g_q, hl = T(0.5) * gl;
  const Vec3<T>& r = rk.r;
  KernelGrad<T> g;
  g.v = {gl * d.x + gq2 * r.x, gl * d.y + gq2 * r.y, gl * d.z + gq2 * r.z};
  g.a.xx = g_s * d.x * d.x + gl * r.x * d.x + g_q * r.x * r.x;
  g.a.yy = g_s * d.y * d.y + gl * r.y * d.y + g_q * r.y * r.y;
  g.a.zz = g_s * d.z * d.z + gl * r.z * d.z + g_q * r.z * r.z;
  g.a.xy = g_s * d.x * d.y + hl * (r.x * d.y + d.x * r.y) + g_q * r.x * r.y;
  g.a.xz = g_s * d.x * d.z + hl * (r.x * d.z + d.x * r.z) + g_q * r.x * r.z;
  g.a.yz = g_s * d.y * d.z + hl * (r.y * d.z + d.y * r.z) + g_q * r.y * r.z;
  return g;
}

// Adjugate (upper triangle) and determinant of a symmetric A: A^-1 = adj / det.
struct Adjugate {
  Sym3<double> c;
  double det;
};

NBF_HD Adjugate adjugate(const Sym3<double>& a) {
  const double c_xx = a.yy * a.zz - a.yz * a.yz, c_xy = a.xz * a.yz - a.xy * a.zz, c_xz = a.xy * a.yz - a.xz * a.yy;
  const double c_yy = a.xx * a.zz - a.xz * a.xz, c_yz = a.xy * a.xz - a.xx * a.yz, c_zz = a.xx * a.yy - a.xy * a.xy;
  return {{c_xx, c_xy, c_xz, c_yy, c_yz, c_zz}, a.xx * c_xx + a.xy * c_xy + a.xz * c_xz};
}

// ---------------------------------------------------------------------------------------------
// Screen-space bound of the truncated ellipsoid E = {x : (x-mu)^T A (x-mu) <= tau}: a ray has
// q < tau iff it meets E. With M = tau A^{-1} the image dual conic is C* = K (M - mu mu^T) K^T and
// the u-range of the outline solves C*33 u^2 - 2 C*13 u + C*11 = 0 (v likewise). Computed in
// double whatever the input dtype. Returns false when E is not wholly in front of the camera
// (mu_z <= sqrt(M33)) or the conic is degenerate: the caller must then treat the kernel as
// covering every pixel.
// ---------------------------------------------------------------------------------------------
NBF_HD bool screen_bounds(const Vec3<double>& mu, const Sym3<double>& a, double tau, double fx, double fy, double cx,
                          double cy, double* u_lo, double* u_hi, double* v_lo, double* v_hi) {
  const Adjugate adj = adjugate(a);
  if (!(adj.det > 0.0)) return false;
  const double k = tau / adj.det;
  const Sym3<double>& c = adj.c;
  const double m_xx = k * c.xx - mu.x * mu.x, m_xy = k * c.xy - mu.x * mu.y, m_xz = k * c.xz - mu.x * mu.z;
  const double m_yy = k * c.yy - mu.y * mu.y, m_yz = k * c.yz - mu.y * mu.z, m_zz = k * c.zz - mu.z * mu.z;
  (void)m_xy;
  if (!(mu.z > 0.0) || !(m_zz < 0.0)) return false;  // m_zz = M33 - mu_z^2
  const double c33 = m_zz;
  const double c13 = fx * m_xz + cx * m_zz, c11 = fx * fx * m_xx + 2.0 * fx * cx * m_xz + cx * cx * m_zz;
  const double c23 = fy * m_yz + cy * m_zz, c22 = fy * fy * m_yy + 2.0 * fy * cy * m_yz + cy * cy * m_zz;
  const double disc_u = c13 * c13 - c11 * c33, disc_v = c23 * c23 - c22 * c33;
  if (!(disc_u >= 0.0) || !(disc_v >= 0.0)) return false;
  const double ru = sqrt(disc_u), rv = sqrt(disc_v);
  const double u1 = (c13 + ru) / c33, u2 = (c13 - ru) / c33;
  const double v1 = (c23 + rv) / c33, v2 = (c23 - rv) / c33;
  *u_lo = u1 < u2 ? u1 : u2;
  *u_hi = u1 < u2 ? u2 : u1;
  *v_lo = v1 < v2 ? v1 : v2;
  *v_hi = v1 < v2 ? v2 : v1;
  return is_finite(*u_lo) && is_finite(*u_hi) && is_finite(*v_lo) && is_finite(*v_hi);
}

// Lower bound on l of any candidate of a kernel (for depth-ordered traversal), computed in double.
// A candidate has q < tau, so its peak l d lies in E = {x : (x-mu)^T A (x-mu) <= tau}; for l > 0
// and the unit u = mu / |mu|, l = |l d| >= (l d).u >= min_{x in E} x.u = |mu| - sqrt(tau u^T A^-1 u).
// So the bound needs near >= 0 (callers check). Margins cover the float32 evaluation of q (tau
// grows by 1% + 0.05) and of l (relative 1e-5, scaled by sqrt(tr(A) tr(A^-1)), which bounds the
// square root of A's condition number: l = mu^T A d / d^T A d loses that much more). -inf when no
// finite bound exists (then the kernel is never skipped).
NBF_HD double depth_lower_bound(const Vec3<double>& mu, const Sym3<double>& a, double tau) {
  const Adjugate adj = adjugate(a);
  const double norm = sqrt(dot(mu, mu));
  if (!(adj.det > 0.0) || !(norm > 0.0)) return -INFINITY;
  const Vec3<double> u = {mu.x / norm, mu.y / norm, mu.z / norm};
  const double u_inv_u = dot(u, mul(adj.c, u)) / adj.det;
  const double ext = sqrt((1.01 * tau + 0.05) * (u_inv_u > 0.0 ? u_inv_u : 0.0));
  const double cond_root = sqrt((a.xx + a.yy + a.zz) * (adj.c.xx + adj.c.yy + adj.c.zz) / adj.det);
  const double lb = norm - ext - 1e-5 * norm * (1.0 + cond_root);
  return is_finite(lb) ? lb : -INFINITY;
}

// Inclusive pixel rectangle [x0, x1] x [y0, y1] a kernel can touch, clamped to the image; empty
// when x0 > x1. One pixel of padding covers the rounding of the float evaluation of q.
struct PixelRect {
  int x0, y0, x1, y1;
};

NBF_HD PixelRect kernel_pixel_rect(const Vec3<double>& mu, const Sym3<double>& a, double tau, double fx, double fy,
                                   double cx, double cy, int height, int width) {
  double u_lo, u_hi, v_lo, v_hi;
  if (!screen_bounds(mu, a, tau, fx, fy, cx, cy, &u_lo, &u_hi, &v_lo, &v_hi)) return {0, 0, width - 1, height - 1};
  const double pad = 1.0;
  const double lo_x = u_lo - pad, hi_x = u_hi + pad, lo_y = v_lo - pad, hi_y = v_hi + pad;
  if (hi_x < 0.0 || hi_y < 0.0 || lo_x > double(width - 1) || lo_y > double(height - 1)) return {0, 0, -1, -1};
  const int x0 = lo_x < 0.0 ? 0 : int(ceil(lo_x)), y0 = lo_y < 0.0 ? 0 : int(ceil(lo_y));
  const int x1 = hi_x > double(width - 1) ? width - 1 : int(floor(hi_x));
  const int y1 = hi_y > double(height - 1) ? height - 1 : int(floor(hi_y));
  return {x0, y0, x1, y1};
}

}  // namespace nbf

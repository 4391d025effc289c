// Torch-free checks of csrc/render/render_math.h (run by ctest): the closed forms against
// brute-force minimisation, every VJP against central finite differences, the screen bound
// against a brute-force pixel scan, the depth bound against float32 candidates, the slot insertion
// against a sort, the CUDA kernels' fast erf terms against double erf. Exits non-zero on failure.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <limits>
#include <random>
#include <vector>

#include "render/render_math.h"

using namespace nbf;

static int failures = 0;

#define EXPECT(cond, ...)                   \
  do {                                      \
    if (!(cond)) {                          \
      std::printf("FAIL %s:%d: ", __FILE__, __LINE__); \
      std::printf(__VA_ARGS__);             \
      std::printf("\n");                    \
      ++failures;                           \
    }                                       \
  } while (0)

static std::mt19937 rng(1234);
static double uni(double a, double b) { return std::uniform_real_distribution<double>(a, b)(rng); }

static Sym3<double> random_pd() {
  // L L^T + 0.5 I with a random lower-triangular L: positive definite.
  double l[6];
  for (double& v : l) v = uni(-2, 2);
  const double a00 = l[0] * l[0], a01 = l[0] * l[1], a02 = l[0] * l[3];
  const double a11 = l[1] * l[1] + l[2] * l[2], a12 = l[1] * l[3] + l[2] * l[4];
  const double a22 = l[3] * l[3] + l[4] * l[4] + l[5] * l[5];
  return {a00 + 0.5, a01, a02, a11 + 0.5, a12, a22 + 0.5};
}

static Vec3<double> unit(Vec3<double> v) {
  const double n = std::sqrt(dot(v, v));
  return {v.x / n, v.y / n, v.z / n};
}

static double quad_at(const Vec3<double>& mu, const Sym3<double>& a, const Vec3<double>& d, double t) {
  const Vec3<double> r = {mu.x - t * d.x, mu.y - t * d.y, mu.z - t * d.z};
  return dot(r, mul(a, r));
}

static void test_closed_form_is_the_minimum() {
  for (int it = 0; it < 200; ++it) {
    const Sym3<double> a = random_pd();
    const Vec3<double> mu = {uni(-1, 1), uni(-1, 1), uni(1, 4)};
    const Vec3<double> d = unit({uni(-0.5, 0.5), uni(-0.5, 0.5), 1.0});
    const RayKernel<double> rk = eval_ray_kernel(d, mu, a);
    // Golden-section search of the quadratic along the ray.
    double lo = -20, hi = 20;
    for (int k = 0; k < 200; ++k) {
      const double m1 = lo + (hi - lo) * 0.381966, m2 = hi - (hi - lo) * 0.381966;
      if (quad_at(mu, a, d, m1) < quad_at(mu, a, d, m2)) {
        hi = m2;
      } else {
        lo = m1;
      }
    }
    const double t = 0.5 * (lo + hi);
    EXPECT(std::fabs(rk.l - t) < 1e-6, "l %.9f vs argmin %.9f", rk.l, t);
    EXPECT(std::fabs(rk.q - quad_at(mu, a, d, t)) < 1e-9, "q %.12f vs min %.12f", rk.q, quad_at(mu, a, d, t));
    EXPECT(std::fabs(rk.s - dot(d, mul(a, d))) < 1e-12, "s");
  }
}

// L = cs s + cl l + cq q of one (ray, kernel) pair; its gradient from ray_kernel_vjp (g_mu = A v).
static double pair_loss(const Vec3<double>& d, const Vec3<double>& mu, const Sym3<double>& a, double cs, double cl, double cq) {
  const RayKernel<double> rk = eval_ray_kernel(d, mu, a);
  return cs * rk.s + cl * rk.l + cq * rk.q;
}

static void test_pair_vjp_matches_finite_differences() {
  const double h = 1e-6;
  for (int it = 0; it < 100; ++it) {
    const Sym3<double> a = random_pd();
    const Vec3<double> mu = {uni(-1, 1), uni(-1, 1), uni(1, 4)};
    const Vec3<double> d = unit({uni(-0.5, 0.5), uni(-0.5, 0.5), 1.0});
    const double cs = uni(-1, 1), cl = uni(-1, 1), cq = uni(-1, 1);
    const KernelGrad<double> g = ray_kernel_vjp(d, eval_ray_kernel(d, mu, a), cs, cl, cq);
    const Vec3<double> g_mu = mul(a, g.v);
    // Central differences of L in the 3 entries of mu, then the 6 of A. A symmetric perturbation
    // E of entry (i, j) changes both (i, j) and (j, i): dL = g_A : E.
    const double analytic[9] = {g_mu.x, g_mu.y, g_mu.z, g.a.xx, 2 * g.a.xy, 2 * g.a.xz, g.a.yy, 2 * g.a.yz, g.a.zz};
    for (int e = 0; e < 9; ++e) {
      Vec3<double> mp = mu, mm = mu;
      Sym3<double> ap = a, am = a;
      if (e < 3) {
        (&mp.x)[e] += h, (&mm.x)[e] -= h;
      } else {
        (&ap.xx)[e - 3] += h, (&am.xx)[e - 3] -= h;
      }
      const double fd = (pair_loss(d, mp, ap, cs, cl, cq) - pair_loss(d, mm, am, cs, cl, cq)) / (2 * h);
      EXPECT(std::fabs(fd - analytic[e]) < 1e-6 * (1 + std::fabs(fd)), "d/d(mu, A)[%d]: fd %.9f vs %.9f", e, fd,
             analytic[e]);
    }
  }
}

static void test_composite_and_its_vjp() {
  // One kernel hit through its centre (q = 0) weighs exactly 1 with absorptivity 1.
  {
    double s[4] = {3.0}, l[4] = {2.0}, q[4] = {0.0}, w[4];
    composite<double, 4>(1, s, l, q, 1.0, w);
    EXPECT(std::fabs(w[0] - 1.0) < 1e-15 && w[1] == 0.0, "centre hit weighs %.17f", w[0]);
  }
  const double h = 1e-6;
  for (int it = 0; it < 50; ++it) {
    constexpr int CAP = 10;
    const int n = 1 + it % CAP;
    double s[CAP], l[CAP], q[CAP], w[CAP], c[CAP], gs[CAP], gl[CAP], gq[CAP];
    for (int j = 0; j < CAP; ++j) {
      s[j] = uni(0.5, 30), l[j] = uni(1, 3), q[j] = uni(0, 5), c[j] = j < n ? uni(-1, 1) : 0.0;
    }
    std::sort(l, l + n);
    const double absorb = uni(0.2, 2.0);
    composite<double, CAP>(n, s, l, q, absorb, w);
    composite_vjp<double, CAP>(n, s, l, q, w, c, absorb, gs, gl, gq);
    auto loss = [&](const double (&ss)[CAP], const double (&ll)[CAP], const double (&qq)[CAP]) {
      double ww[CAP], out = 0;
      composite<double, CAP>(n, ss, ll, qq, absorb, ww);
      for (int j = 0; j < n; ++j) out += c[j] * ww[j];
      return out;
    };
    double* arrays[3] = {s, l, q};
    double* grads[3] = {gs, gl, gq};
    for (int which = 0; which < 3; ++which) {
      for (int j = 0; j < n; ++j) {
        double* v = arrays[which];
        const double keep = v[j];
        v[j] = keep + h;
        const double up = loss(s, l, q);
        v[j] = keep - h;
        const double down = loss(s, l, q);
        v[j] = keep;
        const double fd = (up - down) / (2 * h);
        EXPECT(std::fabs(fd - grads[which][j]) < 1e-6 * (1 + std::fabs(fd)), "composite vjp %d[%d]: fd %.9f vs %.9f",
               which, j, fd, grads[which][j]);
      }
    }
  }
}

// n occupied slots in ascending l (spread_kind 0, 1, 2: overlapping to far apart), the rest
// empty, and a cotangent per slot.
template <typename T, int CAP>
static void random_slots(int n, int spread_kind, T (&s)[CAP], T (&l)[CAP], T (&q)[CAP], T (&gw)[CAP]) {
  const double spread = spread_kind == 0 ? 0.02 : (spread_kind == 1 ? 0.3 : 3.0);
  std::vector<double> ls;
  for (int j = 0; j < n; ++j) ls.push_back(5 + spread * uni(0, 1));
  std::sort(ls.begin(), ls.end());
  for (int j = 0; j < CAP; ++j) {
    s[j] = j < n ? T(uni(100, 5000)) : T(1);
    l[j] = j < n ? T(ls[j]) : T(0);
    q[j] = j < n ? T(uni(0, 20)) : T(0);
    gw[j] = T(uni(-1, 1));
  }
}

// composite_columns / composite_vjp_columns (slot state in strided memory, the CUDA tile kernels'
// layout) against composite / composite_vjp: the forward sums per slot in the same order (equal
// up to the last bit, held to 1e-6 relative for float's contractions); the VJP factors its sums
// differently, so it agrees to rounding (double: 1e-12 of the largest cotangent; float: 1e-4,
// sums of up to 32 terms with cancellation at 6e-8 each). n_max > n pads with zero registers
// as a warp's loop bound does.
template <typename T, int CAP>
static void check_columns(double vjp_tol) {
  const int stride = 3;
  for (int it = 0; it < 300; ++it) {
    const int n = it % (CAP + 1), n_max = std::min(CAP, n + (it / 3) % 3);  // n = 0 too; padding at every spread
    T s[CAP], l[CAP], q[CAP], gw[CAP], w1[CAP], w2[CAP];
    const T absorb = T(it % 4 == 3 ? 0.0 : 1.0 + 0.5 * (it % 4));
    random_slots(n, it % 3, s, l, q, gw);
    // Columns: garbage beyond n (never read there), registers zero beyond n.
    std::vector<T> lc(CAP * stride, T(-7)), rs(CAP * stride, T(-7)), pk(CAP * stride, T(-7));
    T lr[CAP], c[CAP];
    for (int j = 0; j < CAP; ++j) {
      if (j < n) lc[j * stride] = l[j], rs[j * stride] = std::sqrt(s[j]), pk[j * stride] = std::exp(-q[j]);
      lr[j] = j < n ? l[j] : T(0);
    }
    composite<T, CAP>(n, s, l, q, absorb, w1);
    composite_columns<T, CAP>(n, n_max, lr, absorb, lc.data(), rs.data(), pk.data(), stride, w2);
    for (int j = 0; j < CAP; ++j)
      EXPECT(std::fabs(double(w1[j]) - double(w2[j])) <= 1e-6 * std::fabs(double(w1[j])), "columns w[%d] %.9g vs %.9g",
             j, double(w2[j]), double(w1[j]));
    for (int j = 0; j < CAP; ++j) c[j] = j < n ? gw[j] * w1[j] : T(0);
    T ones[CAP], a1[CAP], b1[CAP], c1[CAP];
    for (int j = 0; j < CAP; ++j) ones[j] = T(1);
    composite_vjp<T, CAP>(n, s, l, q, ones, c, absorb, a1, b1, c1);
    composite_vjp_columns<T, CAP>(n, n_max, lr, c, absorb, lc.data(), rs.data(), pk.data(), stride);
    // g_s and g_q against their own scales (g_s is orders of magnitude below the others); g_l,
    // whose pair terms cancel (exactly 0 for n = 1), against the size of those terms,
    // a sum_m |c_m| e^{-q_j} sqrt(s_j) rho(m, j) + a |c_j| sum_i e^{-q_i} sqrt(s_i) rho(j, i).
    double l_terms = 0;
    for (int j = 0; j < n; ++j) {
      double t = 0;
      for (int m = 0; m < n; ++m) {
        const double rj = std::sqrt(double(s[j])), ri = std::sqrt(double(s[m]));
        const double rho_mj = gauss_density((double(l[m]) - double(l[j])) * rj);
        const double rho_jm = gauss_density((double(l[j]) - double(l[m])) * ri);
        t += std::fabs(double(c[m])) * std::exp(-double(q[j])) * rj * rho_mj +
             std::fabs(double(c[j])) * std::exp(-double(q[m])) * ri * rho_jm;
      }
      l_terms = std::max(l_terms, double(absorb) * t);
    }
    const T* ref[3] = {a1, b1, c1};
    const std::vector<T>* got[3] = {&rs, &lc, &pk};
    for (int o = 0; o < 3; ++o) {
      double scale = o == 1 ? l_terms : 1e-30;
      for (int j = 0; j < n; ++j) scale = std::max(scale, std::fabs(double(ref[o][j])));
      for (int j = 0; j < n; ++j) {
        const double err = std::fabs(double(ref[o][j]) - double((*got[o])[j * stride]));
        EXPECT(err <= vjp_tol * scale, "columns vjp %s slot %d of %d (CAP %d): error %.3g of scale %.3g",
               o == 0 ? "g_s" : (o == 1 ? "g_l" : "g_q"), j, n, CAP, err, scale);
      }
    }
    for (int j = n; j < CAP; ++j)
      EXPECT(lc[j * stride] == T(-7) && rs[j * stride] == T(-7) && pk[j * stride] == T(-7),
             "columns vjp wrote slot %d beyond n = %d", j, n);
  }
}

static void test_column_compositing_matches() {
  check_columns<double, 1>(1e-12), check_columns<double, 4>(1e-12), check_columns<double, 10>(1e-12);
  check_columns<double, 16>(1e-12), check_columns<double, 32>(1e-12);
  check_columns<float, 10>(1e-4), check_columns<float, 16>(1e-4), check_columns<float, 32>(1e-4);
}

static void test_screen_bound_contains_every_candidate_pixel() {
  const int H = 48, W = 64;
  const double fx = 50, fy = 55, cx = 31.3, cy = 23.8, tau = 23.03;
  int checked = 0;
  for (int it = 0; it < 300; ++it) {
    Sym3<double> a = random_pd();
    const double scale = std::pow(10.0, uni(-1, 3));
    a = {a.xx * scale, a.xy * scale, a.xz * scale, a.yy * scale, a.yz * scale, a.zz * scale};
    const Vec3<double> mu = {uni(-3, 3), uni(-3, 3), uni(0.2, 6)};
    const PixelRect r = kernel_pixel_rect(mu, a, tau, fx, fy, cx, cy, H, W);
    for (int row = 0; row < H; ++row)
      for (int col = 0; col < W; ++col) {
        const RayKernel<double> rk = eval_ray_kernel(pixel_ray<double>(row, col, fx, fy, cx, cy), mu, a);
        if (rk.q < tau && rk.l > -1e9) {
          ++checked;
          EXPECT(col >= r.x0 && col <= r.x1 && row >= r.y0 && row <= r.y1,
                 "pixel (%d, %d) with q = %.3f lies outside the bound [%d..%d] x [%d..%d]", row, col, rk.q, r.x0,
                 r.x1, r.y0, r.y1);
        }
      }
  }
  EXPECT(checked > 1000, "too few candidate pixels (%d) for the bound test to mean anything", checked);
}

// depth_lower_bound must not exceed l of any candidate, with l and q evaluated in float32 as the
// kernels do (the bound rounded down to float, as the CUDA packing does), for ill-conditioned
// kernels too (scales 1e-3..1e5 per axis): rays through random points of the truncated ellipsoid.
static void test_depth_bound_is_below_every_candidate() {
  const double tau = 23.03;
  int checked = 0, tight = 0;
  for (int it = 0; it < 400; ++it) {
    // A = R diag(s) R^T with a random rotation (Gram-Schmidt) and log-uniform axis scales.
    const Vec3<double> e0 = unit({uni(-1, 1), uni(-1, 1), uni(-1, 1)});
    Vec3<double> e1 = {uni(-1, 1), uni(-1, 1), uni(-1, 1)};
    const double p01 = dot(e1, e0);
    e1 = unit({e1.x - p01 * e0.x, e1.y - p01 * e0.y, e1.z - p01 * e0.z});
    const Vec3<double> e2 = {e0.y * e1.z - e0.z * e1.y, e0.z * e1.x - e0.x * e1.z, e0.x * e1.y - e0.y * e1.x};
    const double sc[3] = {std::pow(10.0, uni(-3, 5)), std::pow(10.0, uni(-3, 5)), std::pow(10.0, uni(-3, 5))};
    const Vec3<double> ax[3] = {e0, e1, e2};
    Sym3<double> a = {0, 0, 0, 0, 0, 0};
    for (int k = 0; k < 3; ++k) {
      const Vec3<double>& u = ax[k];
      a.xx += sc[k] * u.x * u.x, a.xy += sc[k] * u.x * u.y, a.xz += sc[k] * u.x * u.z;
      a.yy += sc[k] * u.y * u.y, a.yz += sc[k] * u.y * u.z, a.zz += sc[k] * u.z * u.z;
    }
    const Vec3<double> mu = {uni(-3, 3), uni(-3, 3), uni(0.1, 40)};
    // Round the kernel to float first: the bound is computed from the float inputs.
    const Vec3<float> muf = {float(mu.x), float(mu.y), float(mu.z)};
    const Sym3<float> af = {float(a.xx), float(a.xy), float(a.xz), float(a.yy), float(a.yz), float(a.zz)};
    if (!kernel_valid(muf, af)) continue;
    const double lb = depth_lower_bound({double(muf.x), double(muf.y), double(muf.z)},
                                        {double(af.xx), double(af.xy), double(af.xz), double(af.yy), double(af.yz),
                                         double(af.zz)},
                                        tau);
    float lbf = float(lb);
    if (double(lbf) > lb) lbf = std::nextafter(lbf, -INFINITY);
    for (int sample = 0; sample < 100; ++sample) {
      // A point of E: mu + sum_k t_k sqrt(tau / s_k) e_k with |t| <= 1.
      Vec3<double> t = {uni(-1, 1), uni(-1, 1), uni(-1, 1)};
      if (dot(t, t) > 1) continue;
      Vec3<double> x = mu;
      const double tt[3] = {t.x, t.y, t.z};
      for (int k = 0; k < 3; ++k) {
        const double r = tt[k] * std::sqrt(tau / sc[k]);
        x = {x.x + r * ax[k].x, x.y + r * ax[k].y, x.z + r * ax[k].z};
      }
      if (!(x.z > 0)) continue;
      const Vec3<double> dd = unit(x);
      const Vec3<float> d = {float(dd.x), float(dd.y), float(dd.z)};
      const RayKernel<float> rk = eval_ray_kernel(d, muf, af);
      if (!is_candidate(rk, float(tau), 0.f)) continue;
      ++checked;
      tight += rk.l - lbf < 0.01f * std::sqrt(float(dot(mu, mu)));
      EXPECT(rk.l >= lbf, "candidate l = %.9g below the depth bound %.9g (|mu| = %.4g)", rk.l, lbf,
             std::sqrt(dot(mu, mu)));
    }
  }
  EXPECT(checked > 10000, "too few candidates (%d) for the depth bound test to mean anything", checked);
  EXPECT(tight > 100, "the bound is never within 1%% of a candidate's l (%d of %d): too loose to prune", tight, checked);
}

static void test_insert_slot_keeps_the_k_nearest_in_order() {
  constexpr int CAP = 8;
  for (int it = 0; it < 200; ++it) {
    double keys[CAP];
    int ids[CAP];
    for (int j = 0; j < CAP; ++j) keys[j] = std::numeric_limits<double>::infinity(), ids[j] = INT32_MAX;
    std::vector<std::pair<double, int>> all;
    const int count = 1 + it % 30;
    for (int i = 0; i < count; ++i) {
      const double l = std::floor(uni(0, 6));  // many ties, broken by the index
      all.push_back({l, i});
      if (slot_less(l, i, keys[CAP - 1], ids[CAP - 1])) insert_slot(keys, ids, l, i);
    }
    std::sort(all.begin(), all.end());
    for (int j = 0; j < std::min(CAP, count); ++j)
      EXPECT(keys[j] == all[j].first && ids[j] == all[j].second, "slot %d holds (%g, %d), want (%g, %d)", j, keys[j],
             ids[j], all[j].first, all[j].second);
  }
}

static void test_validity() {
  const Vec3<double> mu = {0, 0, 1};
  EXPECT(kernel_valid(mu, Sym3<double>{1, 0, 0, 1, 0, 1}), "identity is valid");
  EXPECT(!kernel_valid(mu, Sym3<double>{1, 2, 0, 1, 0, 1}), "indefinite is invalid");
  EXPECT(!kernel_valid(mu, Sym3<double>{-1, 0, 0, -1, 0, -1}), "negative definite is invalid");
  EXPECT(!kernel_valid(mu, Sym3<double>{0, 0, 0, 0, 0, 0}), "zero is invalid");
  EXPECT(!kernel_valid(Vec3<double>{NAN, 0, 1}, Sym3<double>{1, 0, 0, 1, 0, 1}), "NaN centre is invalid");
  EXPECT(!kernel_valid(mu, Sym3<double>{INFINITY, 0, 0, 1, 0, 1}), "inf precision is invalid");
}

// erf_terms_fast (the CUDA kernels' compositing terms; here its host build, with expf and a true
// division where the device uses __expf and __fdividef) against double erf and exp on a fine
// grid and at the branch points. Bound: 1.5e-7 (the approximation) plus a few float32 roundings
// of O(1) values (6e-8 each; worst seen 3.0e-7); a term that were off by 1e-6 fails. The device
// build's intrinsics add up to ~2e-7 more; the CUDA tests hold it to the CPU backend.
static void test_fast_erf_terms() {
  double worst_erf = 0, worst_density = 0;
  auto check = [&](float x) {
    const ErfTerms<float> t = erf_terms_fast(x);
    const double xd = double(x);
    worst_erf = std::max(worst_erf, std::fabs(double(t.half_1p_erf) - 0.5 * (1.0 + std::erf(xd))));
    worst_density = std::max(worst_density, std::fabs(double(t.density) - std::exp(-xd * xd) / std::sqrt(M_PI)));
  };
  for (int i = -120000; i <= 120000; ++i) check(float(i) * 1e-4f);  // [-12, 12]
  for (float x : {0.f, -0.f, 1e-30f, -1e-30f, 4.f, -4.f, 6.f, -6.f, 30.f, -30.f, 1e30f, -1e30f}) check(x);
  EXPECT(worst_erf <= 4e-7, "fast (1 + erf) / 2 off by %.3e", worst_erf);
  EXPECT(worst_density <= 2e-7, "fast exp(-x^2) / sqrt(pi) off by %.3e", worst_density);
  // Beyond 4 standard deviations the terms saturate as erff's do (within 1e-8 of 0 and 1).
  EXPECT(erf_terms_fast(-4.f).half_1p_erf < 1e-8f && erf_terms_fast(4.f).half_1p_erf > 1.f - 6e-8f, "saturation");
  EXPECT(erf_terms_fast(-1e30f).half_1p_erf == 0.f && erf_terms_fast(1e30f).half_1p_erf == 1.f, "far tails");
  // Its tail is relative-accurate where 1 + erf(x) would cancel: erfc(3) / 2 = 1.1e-5.
  const double tail = 0.5 * std::erfc(3.0);
  EXPECT(std::fabs(erf_terms_fast(-3.f).half_1p_erf - tail) <= 2e-3 * tail, "tail at -3: %.6e vs %.6e",
         double(erf_terms_fast(-3.f).half_1p_erf), tail);
}

int main() {
  test_closed_form_is_the_minimum();
  test_pair_vjp_matches_finite_differences();
  test_composite_and_its_vjp();
  test_column_compositing_matches();
  test_screen_bound_contains_every_candidate_pixel();
  test_depth_bound_is_below_every_candidate();
  test_insert_slot_keeps_the_k_nearest_in_order();
  test_validity();
  test_fast_erf_terms();
  if (failures) {
    std::printf("%d checks failed\n", failures);
    return 1;
  }
  std::printf("render_math: all checks passed\n");
  return 0;
}

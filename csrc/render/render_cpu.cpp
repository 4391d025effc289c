// CPU backend of the renderer (docs/renderer.md): Eigen for the D-wide feature arithmetic,
// at::parallel_for over tiles / pixels / kernels, the per-(ray, kernel) maths from
// render_math.h. Every reduction runs in a fixed order, so results are bitwise identical for
// any thread count.
//
// Forward:  (1) pack each kernel (mu, A_sym, validity) and its screen rectangle (dual-conic
//           bound, render_math.h); (2) bin kernels into square tiles per image (kernel lists in
//           ascending index); (3) per tile, each listed kernel visits the pixels of its
//           rectangle and enters their K-nearest lists; then per pixel composite and gather.
// Backward: (1) per pixel, recompute the slots' s, l, q, weights and their VJP; write one
//           9-float contribution per (pixel, slot); (2) per kernel, sum its contributions in
//           pixel order through a kernel-major index of the slots (the same index splat uses).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "../common/checks.h"
#include "render.h"
#include "render_math.h"

namespace nbf {
namespace {

template <typename T>
struct PackedKernel {
  Vec3<T> mu;
  Sym3<T> a;
  bool valid;
};

template <typename T>
std::vector<PackedKernel<T>> pack_kernels(const T* means, const T* precisions, int64_t count) {
  std::vector<PackedKernel<T>> out(count);
  at::parallel_for(0, count, 2048, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i) {
      const T* m = means + 3 * i;
      PackedKernel<T>& k = out[i];
      k.mu = {m[0], m[1], m[2]};
      k.a = symmetric_part(precisions + 9 * i);
      k.valid = kernel_valid(k.mu, k.a);
    }
  });
  return out;
}

// Kernel lists per tile of one image (CSR), in ascending kernel index, or with depth order in
// ascending (depth lower bound, index).
template <typename T>
struct TileBins {
  int tiles_x = 0, tiles_y = 0;
  std::vector<PixelRect> pixel_rects;  // [N] per kernel; every pixel when binning is off
  std::vector<int64_t> offsets;  // [tiles + 1]
  std::vector<int32_t> kernels;
  std::vector<T> zmin;  // [N] depth_lower_bound per kernel (rounded down to T); empty without depth order
};

template <typename T>
TileBins<T> bin_image(const PackedKernel<T>* kernels, int64_t n, const T* intr, int height, int width, int tile,
                      double cutoff, bool binning, bool depth_order) {
  TileBins<T> bins;
  bins.tiles_x = (width + tile - 1) / tile;
  bins.tiles_y = (height + tile - 1) / tile;
  const int num_tiles = bins.tiles_x * bins.tiles_y;
  std::vector<PixelRect> tiles_of(n);
  bins.pixel_rects.assign(n, PixelRect{0, 0, width - 1, height - 1});
  if (depth_order) bins.zmin.assign(n, -std::numeric_limits<T>::infinity());
  for (int64_t i = 0; i < n; ++i) {
    if (!kernels[i].valid) {
      tiles_of[i] = {0, 0, -1, -1};
      continue;
    }
    const PackedKernel<T>& k = kernels[i];
    const Vec3<double> mu = {double(k.mu.x), double(k.mu.y), double(k.mu.z)};
    const Sym3<double> a = {double(k.a.xx), double(k.a.xy), double(k.a.xz), double(k.a.yy), double(k.a.yz), double(k.a.zz)};
    if (depth_order) {
      const double z = depth_lower_bound(mu, a, cutoff);
      T zt = T(z);
      if (double(zt) > z) zt = std::nextafter(zt, -std::numeric_limits<T>::infinity());  // round down
      bins.zmin[i] = zt;
    }
    if (!binning) {
      tiles_of[i] = {0, 0, bins.tiles_x - 1, bins.tiles_y - 1};
      continue;
    }
    const PixelRect px = kernel_pixel_rect(mu, a, cutoff, intr[0], intr[1], intr[2], intr[3], height, width);
    bins.pixel_rects[i] = px;
    tiles_of[i] = px.x0 > px.x1 || px.y0 > px.y1 ? PixelRect{0, 0, -1, -1}
                                                 : PixelRect{px.x0 / tile, px.y0 / tile, px.x1 / tile, px.y1 / tile};
  }
  bins.offsets.assign(num_tiles + 1, 0);
  for (int64_t i = 0; i < n; ++i) {
    const PixelRect& r = tiles_of[i];
    for (int ty = r.y0; ty <= r.y1; ++ty)
      for (int tx = r.x0; tx <= r.x1; ++tx) ++bins.offsets[ty * bins.tiles_x + tx + 1];
  }
  for (int t = 0; t < num_tiles; ++t) bins.offsets[t + 1] += bins.offsets[t];
  bins.kernels.resize(bins.offsets[num_tiles]);
  std::vector<int64_t> cursor(bins.offsets.begin(), bins.offsets.end() - 1);
  for (int64_t i = 0; i < n; ++i) {
    const PixelRect& r = tiles_of[i];
    for (int ty = r.y0; ty <= r.y1; ++ty)
      for (int tx = r.x0; tx <= r.x1; ++tx) bins.kernels[cursor[ty * bins.tiles_x + tx]++] = int32_t(i);
  }
  if (depth_order) {
    for (int t = 0; t < num_tiles; ++t)
      std::sort(bins.kernels.begin() + bins.offsets[t], bins.kernels.begin() + bins.offsets[t + 1],
                [&](int32_t x, int32_t y) { return bins.zmin[x] < bins.zmin[y] || (bins.zmin[x] == bins.zmin[y] && x < y); });
  }
  return bins;
}

template <typename T>
using RowMap = Eigen::Map<Eigen::Matrix<T, 1, Eigen::Dynamic>>;
template <typename T>
using ConstRowMap = Eigen::Map<const Eigen::Matrix<T, 1, Eigen::Dynamic>>;

// Per-pixel selection state of one tile: the nearest candidates so far, ascending (l, index).
template <typename T, int CAP>
struct SlotList {
  T l[CAP];
  int ids[CAP];
};

// Kernel-major selection over one tile: each kernel of the tile's list visits only the pixels
// of its screen rectangle, so the work is the sum of the kernels' footprints rather than
// (pixels x list length). The result is the same as testing every pixel against every kernel:
// the selection order (l, index) is total, and pixels outside a rectangle have q >= tau. With
// depth order (lists sorted by depth lower bound) a pixel skips a kernel whose bound is past its
// K-th slot, and the tile stops once every pixel's K-th slot is nearer than the next bound.
template <typename T, int CAP>
void forward_tile(const PackedKernel<T>* kernels, const TileBins<T>& bins, int tile_id, int tile, const T* intr,
                  const T* feats, int64_t dim, int height, int width, int k, T cutoff, T near, T absorptivity,
                  T* out_f, T* out_w, int32_t* out_i) {
  const int tx = tile_id % bins.tiles_x, ty = tile_id / bins.tiles_x;
  const int r0 = ty * tile, c0 = tx * tile, r1 = std::min(height, r0 + tile) - 1, c1 = std::min(width, c0 + tile) - 1;
  const int tw = c1 - c0 + 1, th = r1 - r0 + 1;
  std::vector<Vec3<T>> rays(size_t(tw) * th);
  std::vector<SlotList<T, CAP>> slots(rays.size());
  for (int row = r0; row <= r1; ++row)
    for (int col = c0; col <= c1; ++col) {
      const size_t p = size_t(row - r0) * tw + (col - c0);
      rays[p] = pixel_ray(row, col, intr[0], intr[1], intr[2], intr[3]);
      for (int j = 0; j < CAP; ++j) {
        slots[p].l[j] = std::numeric_limits<T>::infinity();
        slots[p].ids[j] = std::numeric_limits<int>::max();
      }
    }
  const bool ordered = !bins.zmin.empty();
  for (int64_t c = bins.offsets[tile_id]; c < bins.offsets[tile_id + 1]; ++c) {
    const int id = bins.kernels[c];
    const T zk = ordered ? bins.zmin[id] : -std::numeric_limits<T>::infinity();
    if (ordered && (c - bins.offsets[tile_id]) % 32 == 31) {
      T farthest = -std::numeric_limits<T>::infinity();  // of the tile's K-th slots (inf while one is open)
      for (const SlotList<T, CAP>& sl : slots) farthest = std::max(farthest, sl.l[k - 1]);
      if (zk > farthest) break;
    }
    const PixelRect& r = bins.pixel_rects[id];
    const PackedKernel<T>& kn = kernels[id];
    for (int row = std::max(r.y0, r0); row <= std::min(r.y1, r1); ++row)
      for (int col = std::max(r.x0, c0); col <= std::min(r.x1, c1); ++col) {
        const size_t p = size_t(row - r0) * tw + (col - c0);
        SlotList<T, CAP>& sl = slots[p];
        if (zk > sl.l[k - 1]) continue;  // every candidate's l is at least its bound
        const RayKernel<T> rk = eval_ray_kernel(rays[p], kn.mu, kn.a);
        if (is_candidate(rk, cutoff, near) && slot_less(rk.l, id, sl.l[k - 1], sl.ids[k - 1]))
          insert_slot(sl.l, sl.ids, rk.l, id);
      }
  }
  for (int row = r0; row <= r1; ++row)
    for (int col = c0; col <= c1; ++col) {
      const size_t p = size_t(row - r0) * tw + (col - c0);
      const SlotList<T, CAP>& sl = slots[p];
      const int64_t pix = int64_t(row) * width + col;
      int n = 0;
      while (n < k && sl.ids[n] != std::numeric_limits<int>::max()) ++n;
      T s[CAP], q[CAP], w[CAP];
      for (int j = 0; j < n; ++j) {
        const RayKernel<T> rk = eval_ray_kernel(rays[p], kernels[sl.ids[j]].mu, kernels[sl.ids[j]].a);
        s[j] = rk.s;
        q[j] = rk.q;
      }
      composite<T, CAP>(n, s, sl.l, q, absorptivity, w);
      RowMap<T> f(out_f + pix * dim, dim);
      f.setZero();
      for (int j = 0; j < k; ++j) {
        out_w[pix * k + j] = j < n ? w[j] : T(0);
        out_i[pix * k + j] = j < n ? sl.ids[j] : -1;
        if (j < n) f.noalias() += w[j] * ConstRowMap<T>(feats + int64_t(sl.ids[j]) * dim, dim);
      }
    }
}

// Kernel-major index of the occupied slots of one image: entries (pixel * K + slot) grouped by
// kernel, each group in ascending pixel order. Shared by splat and the render backward.
struct KernelMajor {
  std::vector<int64_t> offsets;  // [N + 1]
  std::vector<int64_t> entries;
};

KernelMajor kernel_major(const int32_t* idx, int64_t slots, int64_t n) {
  KernelMajor km;
  km.offsets.assign(n + 1, 0);
  for (int64_t e = 0; e < slots; ++e) {
    const int32_t i = idx[e];
    TORCH_CHECK_VALUE(i < n, "indices hold kernel ", i, " but num_kernels is ", n);
    if (i >= 0) ++km.offsets[i + 1];
  }
  for (int64_t i = 0; i < n; ++i) km.offsets[i + 1] += km.offsets[i];
  km.entries.resize(km.offsets[n]);
  std::vector<int64_t> cursor(km.offsets.begin(), km.offsets.end() - 1);
  for (int64_t e = 0; e < slots; ++e)
    if (idx[e] >= 0) km.entries[cursor[idx[e]]++] = e;
  return km;
}

std::vector<KernelMajor> kernel_major_all(const int32_t* idx, int64_t b, int64_t slots, int64_t n) {
  std::vector<KernelMajor> out(b);
  at::parallel_for(0, b, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i) out[i] = kernel_major(idx + i * slots, slots, n);
  });
  return out;
}

template <typename T>
void forward_impl(const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features,
                  const at::Tensor& intrinsics, int height, int width, int k, double cutoff, double near,
                  double absorptivity, int tile, bool binning, at::Tensor& out_f, at::Tensor& out_w,
                  at::Tensor& out_i) {
  const int64_t b = means.size(0), n = means.size(1), dim = features.size(-1);
  const bool shared = features.dim() == 2;
  const auto kernels = pack_kernels(means.data_ptr<T>(), precisions.data_ptr<T>(), b * n);
  const T* intr = intrinsics.data_ptr<T>();
  // Depth-ordered traversal with early termination where binned (binning off is the plain
  // traversal that tests compare against); its bound needs l > 0.
  const bool depth_order = binning && near >= 0.0;
  std::vector<TileBins<T>> bins(b);
  at::parallel_for(0, b, 1, [&](int64_t lo, int64_t hi) {
    for (int64_t i = lo; i < hi; ++i)
      bins[i] = bin_image(kernels.data() + i * n, n, intr + 4 * i, height, width, tile, cutoff, binning, depth_order);
  });
  const int tiles = bins[0].tiles_x * bins[0].tiles_y;
  const int64_t pixels = int64_t(height) * width;
  dispatch_cap(k, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    at::parallel_for(0, b * tiles, 1, [&](int64_t lo, int64_t hi) {
      for (int64_t job = lo; job < hi; ++job) {
        const int64_t i = job / tiles;
        forward_tile<T, CAP>(kernels.data() + i * n, bins[i], int(job % tiles), tile, intr + 4 * i,
                             features.data_ptr<T>() + (shared ? 0 : i * n * dim), dim, height, width, k, T(cutoff),
                             T(near), T(absorptivity), out_f.data_ptr<T>() + i * pixels * dim,
                             out_w.data_ptr<T>() + i * pixels * k, out_i.data_ptr<int32_t>() + i * pixels * k);
      }
    });
  });
}

// ------------------------------------------------------------------------------ backward

constexpr int kContrib = 9;  // v (3) and g_A (6) per (pixel, slot)

template <typename T, int CAP>
void backward_pixel(const PackedKernel<T>* kernels, const int32_t* ids_in, const T* intr, int row, int col, int k,
                    const T* feats, int64_t dim, const T* g_f, const T* g_w_in, T absorptivity, bool geometry,
                    T* contrib, T* w_out) {
  int n = 0;
  while (n < k && ids_in[n] >= 0) ++n;
  if (n == 0) return;
  const Vec3<T> d = pixel_ray(row, col, intr[0], intr[1], intr[2], intr[3]);
  T s[CAP], l[CAP], q[CAP], w[CAP], g_w[CAP], g_s[CAP], g_l[CAP], g_q[CAP];
  RayKernel<T> rk[CAP];
  for (int j = 0; j < n; ++j) {
    rk[j] = eval_ray_kernel(d, kernels[ids_in[j]].mu, kernels[ids_in[j]].a);
    s[j] = rk[j].s;
    l[j] = rk[j].l;
    q[j] = rk[j].q;
  }
  composite<T, CAP>(n, s, l, q, absorptivity, w);
  if (w_out)
    for (int j = 0; j < n; ++j) w_out[j] = w[j];
  if (!geometry) return;
  for (int j = 0; j < n; ++j) {
    T g = g_w_in ? g_w_in[j] : T(0);
    if (g_f) g += ConstRowMap<T>(g_f, dim).dot(ConstRowMap<T>(feats + int64_t(ids_in[j]) * dim, dim));
    g_w[j] = g;
  }
  composite_vjp<T, CAP>(n, s, l, q, w, g_w, absorptivity, g_s, g_l, g_q);
  for (int j = 0; j < n; ++j) {
    const KernelGrad<T> g = ray_kernel_vjp(d, rk[j], g_s[j], g_l[j], g_q[j]);
    T* c = contrib + j * kContrib;
    c[0] = g.v.x, c[1] = g.v.y, c[2] = g.v.z;
    c[3] = g.a.xx, c[4] = g.a.xy, c[5] = g.a.xz, c[6] = g.a.yy, c[7] = g.a.yz, c[8] = g.a.zz;
  }
}

// grad_means = A v, grad_precisions = g_A (already symmetric) from the summed contributions.
// An invalid kernel is never selected: its gradient is zero (A v would be 0 * inf there).
template <typename T>
void finalize_geometry(const PackedKernel<T>& kn, const double* acc, T* g_mu, T* g_a) {
  if (!kn.valid) return;  // outputs are zero-initialized
  if (g_mu) {
    const Vec3<T> v = {T(acc[0]), T(acc[1]), T(acc[2])};
    const Vec3<T> gm = mul(kn.a, v);
    g_mu[0] = gm.x, g_mu[1] = gm.y, g_mu[2] = gm.z;
  }
  if (!g_a) return;
  const T xx = T(acc[3]), xy = T(acc[4]), xz = T(acc[5]), yy = T(acc[6]), yz = T(acc[7]), zz = T(acc[8]);
  const T full[9] = {xx, xy, xz, xy, yy, yz, xz, yz, zz};
  for (int e = 0; e < 9; ++e) g_a[e] = full[e];
}

template <typename T>
void backward_impl(const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features,
                   const at::Tensor& intrinsics, const at::Tensor& indices, const T* g_f, const T* g_w,
                   double absorptivity, bool features_grad, bool geometry_grad, at::Tensor& g_means,
                   at::Tensor& g_prec, at::Tensor& g_feats) {
  const int64_t b = means.size(0), n = means.size(1), dim = features.size(-1);
  const int height = int(indices.size(1)), width = int(indices.size(2)), k = int(indices.size(3));
  const int64_t pixels = int64_t(height) * width, slots = pixels * k;
  const bool shared = features.dim() == 2;
  const auto kernels = pack_kernels(means.data_ptr<T>(), precisions.data_ptr<T>(), b * n);
  const T* intr = intrinsics.data_ptr<T>();
  const int32_t* idx = indices.data_ptr<int32_t>();
  const T* feats = features.data_ptr<T>();
  std::vector<T> contrib(geometry_grad ? b * slots * kContrib : 0);
  std::vector<T> wbuf(features_grad ? b * slots : 0, T(0));
  dispatch_cap(k, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    at::parallel_for(0, b * pixels, 256, [&](int64_t lo, int64_t hi) {
      for (int64_t p = lo; p < hi; ++p) {
        const int64_t i = p / pixels, pix = p % pixels;
        backward_pixel<T, CAP>(kernels.data() + i * n, idx + p * k, intr + 4 * i, int(pix / width),
                               int(pix % width), k, feats + (shared ? 0 : i * n * dim), dim,
                               g_f ? g_f + p * dim : nullptr, g_w ? g_w + p * k : nullptr, T(absorptivity),
                               geometry_grad, geometry_grad ? contrib.data() + p * k * kContrib : nullptr,
                               features_grad ? wbuf.data() + p * k : nullptr);
      }
    });
  });
  const auto km = kernel_major_all(idx, b, slots, n);
  std::vector<T> per_image_feat(features_grad && shared && g_f ? b * n * dim : 0, T(0));
  at::parallel_for(0, b * n, 64, [&](int64_t lo, int64_t hi) {
    Eigen::Matrix<T, 1, Eigen::Dynamic> acc_f(dim);
    for (int64_t job = lo; job < hi; ++job) {
      const int64_t i = job / n, kn = job % n;
      const KernelMajor& m = km[i];
      if (geometry_grad) {
        double acc[kContrib] = {0};  // accumulated in double: thousands of pixels per kernel
        for (int64_t e = m.offsets[kn]; e < m.offsets[kn + 1]; ++e) {
          const T* c = contrib.data() + (i * slots + m.entries[e]) * kContrib;
          for (int t = 0; t < kContrib; ++t) acc[t] += double(c[t]);
        }
        finalize_geometry(kernels[job], acc, g_means.numel() ? g_means.data_ptr<T>() + job * 3 : nullptr,
                          g_prec.numel() ? g_prec.data_ptr<T>() + job * 9 : nullptr);
      }
      if (features_grad && g_f) {
        acc_f.setZero();
        for (int64_t e = m.offsets[kn]; e < m.offsets[kn + 1]; ++e) {
          const int64_t slot = m.entries[e];
          acc_f.noalias() += wbuf[i * slots + slot] * ConstRowMap<T>(g_f + (i * pixels + slot / k) * dim, dim);
        }
        T* dst = shared ? per_image_feat.data() + job * dim : g_feats.data_ptr<T>() + job * dim;
        RowMap<T>(dst, dim) = acc_f;
      }
    }
  });
  if (features_grad && shared && g_f) {
    // Shared features: sum the per-image gradients in image order (deterministic).
    T* dst = g_feats.data_ptr<T>();
    at::parallel_for(0, n, 256, [&](int64_t lo, int64_t hi) {
      for (int64_t kn = lo; kn < hi; ++kn) {
        RowMap<T> out(dst + kn * dim, dim);
        out.setZero();
        for (int64_t i = 0; i < b; ++i) out += ConstRowMap<T>(per_image_feat.data() + (i * n + kn) * dim, dim);
      }
    });
  }
}

template <typename T>
void splat_impl(const at::Tensor& indices, const at::Tensor& weights, const at::Tensor& image_features,
                int64_t n, at::Tensor& sums, at::Tensor& wsums) {
  const int64_t b = indices.size(0), k = indices.size(3), dim = image_features.size(3);
  const int64_t pixels = indices.size(1) * indices.size(2), slots = pixels * k;
  const auto km = kernel_major_all(indices.data_ptr<int32_t>(), b, slots, n);
  const T* w = weights.data_ptr<T>();
  const T* f = image_features.data_ptr<T>();
  at::parallel_for(0, b * n, 64, [&](int64_t lo, int64_t hi) {
    for (int64_t job = lo; job < hi; ++job) {
      const int64_t i = job / n, kn = job % n;
      const KernelMajor& m = km[i];
      RowMap<T> acc(sums.data_ptr<T>() + job * dim, dim);
      acc.setZero();
      T total = T(0);
      for (int64_t e = m.offsets[kn]; e < m.offsets[kn + 1]; ++e) {
        const int64_t slot = m.entries[e];
        const T wt = w[i * slots + slot];
        acc.noalias() += wt * ConstRowMap<T>(f + (i * pixels + slot / k) * dim, dim);
        total += wt;
      }
      wsums.data_ptr<T>()[job] = total;
    }
  });
}

}  // namespace

RenderForwardOut render_forward_cpu(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    int64_t height, int64_t width, int64_t max_kernels, double cutoff, double near, double absorptivity,
    int64_t tile_size, bool binning) {
  const int64_t dim = check_render_inputs(means, precisions, features, intrinsics);
  check_render_sizes(height, width, max_kernels, cutoff);
  TORCH_CHECK_VALUE(tile_size >= 1 && tile_size <= 64, "tile_size must be in 1..64, got ", tile_size);
  const int64_t b = means.size(0);
  auto opts = means.options();
  at::Tensor out_f = at::zeros({b, height, width, dim}, opts);
  at::Tensor out_w = at::zeros({b, height, width, max_kernels}, opts);
  at::Tensor out_i = at::full({b, height, width, max_kernels}, -1, opts.dtype(at::kInt));
  // The CPU backward keeps no state from the forward.
  at::Tensor packed = at::empty({0}, opts.dtype(at::kFloat)), order = at::empty({0}, opts.dtype(at::kInt));
  if (b == 0) return {out_f, out_w, out_i, packed, order};
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "render_forward_cpu", [&] {
    forward_impl<scalar_t>(means, precisions, features, intrinsics, int(height), int(width), int(max_kernels), cutoff,
                           near, absorptivity, int(tile_size), binning, out_f, out_w, out_i);
  });
  return {out_f, out_w, out_i, packed, order};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> render_backward_cpu(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    const at::Tensor& indices, const at::Tensor& weights, const std::optional<at::Tensor>& grad_features_out,
    const std::optional<at::Tensor>& grad_weights, double absorptivity, bool features_grad, bool means_grad,
    bool precisions_grad, bool /*deterministic: the CPU path always is*/,
    const std::optional<at::Tensor>& /*packed: CUDA only*/, const std::optional<at::Tensor>& /*tile_order*/) {
  check_render_inputs(means, precisions, features, intrinsics);
  const int64_t b = means.size(0);
  check_slots(indices, b, indices.size(1), indices.size(2), means.device());
  check_slot_weights(weights, indices, means);  // checked only: the CPU recomputes them
  const int64_t dim = features.size(-1);
  const std::pair<bool, bool> given = check_render_cotangents(grad_features_out, grad_weights, indices, dim, means);
  const bool has_gf = given.first, has_gw = given.second;
  auto opts = means.options();
  at::Tensor g_means = means_grad ? at::zeros_like(means) : at::empty({0}, opts);
  at::Tensor g_prec = precisions_grad ? at::zeros_like(precisions) : at::empty({0}, opts);
  at::Tensor g_feats = features_grad ? at::zeros_like(features) : at::empty({0}, opts);
  const bool geometry_grad = means_grad || precisions_grad;
  if (b == 0 || means.size(1) == 0 || (!has_gf && !has_gw)) return {g_means, g_prec, g_feats};
  // indices come from the caller when the op is used directly: never read past the kernels.
  TORCH_CHECK_VALUE(indices.numel() == 0 || indices.max().item<int32_t>() < means.size(1),
                    "indices hold a kernel index >= N = ", means.size(1));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "render_backward_cpu", [&] {
    backward_impl<scalar_t>(means, precisions, features, intrinsics, indices,
                            has_gf ? grad_features_out->data_ptr<scalar_t>() : nullptr,
                            has_gw ? grad_weights->data_ptr<scalar_t>() : nullptr, absorptivity, features_grad,
                            geometry_grad, g_means, g_prec, g_feats);
  });
  return {g_means, g_prec, g_feats};
}

std::tuple<at::Tensor, at::Tensor> splat_forward_cpu(const at::Tensor& indices, const at::Tensor& weights,
                                                     const at::Tensor& image_features, int64_t num_kernels) {
  check_splat_inputs(indices, weights, image_features, num_kernels);
  const int64_t b = indices.size(0), dim = image_features.size(3);
  at::Tensor sums = at::zeros({b, num_kernels, dim}, weights.options());
  at::Tensor wsums = at::zeros({b, num_kernels}, weights.options());
  if (b == 0) return {sums, wsums};
  AT_DISPATCH_FLOATING_TYPES(weights.scalar_type(), "splat_forward_cpu", [&] {
    splat_impl<scalar_t>(indices, weights, image_features, num_kernels, sums, wsums);
  });
  return {sums, wsums};
}

TORCH_LIBRARY_IMPL(nbf, CPU, m) {
  m.impl("render_forward", &render_forward_cpu);
  m.impl("render_backward", &render_backward_cpu);
  m.impl("splat_forward", &splat_forward_cpu);
}

}  // namespace nbf

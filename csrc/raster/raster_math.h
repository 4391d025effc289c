// Per-face and per-pixel maths of the mesh rasterizer, written once for the CPU (g++) and CUDA
// (nvcc) builds. Every operation is one IEEE-rounded float32 operation in the order of the
// pure-PyTorch reference (nbf_ext.rasterize_mesh_reference), so that all backends give the same
// bits: on the device through the _rn intrinsics, which nvcc never contracts into an FMA; on
// the host through plain operators, compiled with -ffp-contract=off (csrc/build.json).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

#include "../common/macros.h"

namespace nbf {
namespace raster {

#if defined(__CUDA_ARCH__)
NBF_HD float add(float a, float b) { return __fadd_rn(a, b); }
NBF_HD float sub(float a, float b) { return __fsub_rn(a, b); }
NBF_HD float mul(float a, float b) { return __fmul_rn(a, b); }
NBF_HD float div(float a, float b) { return __fdiv_rn(a, b); }
#else
NBF_HD float add(float a, float b) { return a + b; }
NBF_HD float sub(float a, float b) { return a - b; }
NBF_HD float mul(float a, float b) { return a * b; }
NBF_HD float div(float a, float b) { return a / b; }
#endif

constexpr float kNear = 1e-6f;       // smallest depth drawn
constexpr float kMinArea = 1e-12f;   // |twice the signed area| below this: degenerate, not drawn

// One face's screen-space barycentric table: l0 = a0 x + b0 y + c0, l1 likewise, l2 = 1 - l0 - l1,
// the inverse vertex depths, and its pixel box clipped to the image (bw * bh pixels from x0, y0).
struct FaceTable {
  float a0, b0, c0, a1, b1, c1, iz0, iz1, iz2;
  int32_t x0, y0, bw, bh;
};

NBF_HD float clampf(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }

// The table of face f (vertex ids tri[0..2]) of one mesh (verts [V, 3]); false when the face is
// not drawn: an index outside 0..V-1, a vertex at depth <= kNear, a degenerate or off-screen face.
NBF_HD bool face_table(const float* verts, int64_t num_verts, const int64_t* tri, int32_t height, int32_t width,
                       FaceTable& t) {
  float xs[3], ys[3], zs[3];
  for (int i = 0; i < 3; ++i) {
    const int64_t v = tri[i];
    if (v < 0 || v >= num_verts) return false;
    xs[i] = verts[3 * v];
    ys[i] = verts[3 * v + 1];
    zs[i] = verts[3 * v + 2];
    if (!(zs[i] > kNear)) return false;
  }
  const float xmin = fminf(fminf(xs[0], xs[1]), xs[2]), xmax = fmaxf(fmaxf(xs[0], xs[1]), xs[2]);
  const float ymin = fminf(fminf(ys[0], ys[1]), ys[2]), ymax = fmaxf(fmaxf(ys[0], ys[1]), ys[2]);
  t.x0 = static_cast<int32_t>(clampf(ceilf(xmin), 0.f, static_cast<float>(width - 1)));
  t.y0 = static_cast<int32_t>(clampf(ceilf(ymin), 0.f, static_cast<float>(height - 1)));
  const int32_t x1 = static_cast<int32_t>(clampf(floorf(xmax), -1.f, static_cast<float>(width - 1)));
  const int32_t y1 = static_cast<int32_t>(clampf(floorf(ymax), -1.f, static_cast<float>(height - 1)));
  t.bw = x1 - t.x0 + 1;
  t.bh = y1 - t.y0 + 1;
  if (t.bw <= 0 || t.bh <= 0) return false;
  const float area = sub(mul(sub(xs[1], xs[0]), sub(ys[2], ys[0])), mul(sub(xs[2], xs[0]), sub(ys[1], ys[0])));
  if (!(fabsf(area) > kMinArea)) return false;
  const float inv = div(1.f, area);
  t.a0 = mul(sub(ys[1], ys[2]), inv);
  t.b0 = mul(sub(xs[2], xs[1]), inv);
  t.c0 = mul(sub(mul(xs[1], ys[2]), mul(xs[2], ys[1])), inv);
  t.a1 = mul(sub(ys[2], ys[0]), inv);
  t.b1 = mul(sub(xs[0], xs[2]), inv);
  t.c1 = mul(sub(mul(xs[2], ys[0]), mul(xs[0], ys[2])), inv);
  t.iz0 = div(1.f, zs[0]);
  t.iz1 = div(1.f, zs[1]);
  t.iz2 = div(1.f, zs[2]);
  return true;
}

// Barycentrics over depth w_i = l_i / z_i at pixel centre (px, py), and their sum (the inverse
// depth there); false when the centre is outside the face.
NBF_HD bool pixel_weights(const FaceTable& t, int32_t px, int32_t py, float w[3], float& iz) {
  const float x = static_cast<float>(px), y = static_cast<float>(py);
  const float l0 = add(add(mul(t.a0, x), mul(t.b0, y)), t.c0);
  const float l1 = add(add(mul(t.a1, x), mul(t.b1, y)), t.c1);
  const float l2 = sub(sub(1.f, l0), l1);
  if (!(l0 >= 0.f && l1 >= 0.f && l2 >= 0.f)) return false;
  w[0] = mul(l0, t.iz0);
  w[1] = mul(l1, t.iz1);
  w[2] = mul(l2, t.iz2);
  iz = add(add(w[0], w[1]), w[2]);
  return true;
}

// The depth-test key: inverse depth in the high 32 bits (non-negative floats order as their bit
// patterns), face id + 1 in the low 32 (ties: the highest face); 0 is an empty pixel.
NBF_HD uint64_t depth_key(float iz, int64_t face) {
  const float z = iz > 0.f ? iz : 0.f;  // -0 (and never-seen negatives) as +0
  uint32_t bits;
#if defined(__CUDA_ARCH__)
  bits = __float_as_uint(z);
#else
  std::memcpy(&bits, &z, sizeof bits);
#endif
  return (static_cast<uint64_t>(bits) << 32) | static_cast<uint64_t>(face + 1);
}

}  // namespace raster
}  // namespace nbf

// CUDA backend of the renderer (RENDERER.md), float32. The per-(ray, kernel) maths and the
// compositing come from render_math.h, shared with the CPU backend.
//
// Forward, one stream, no host synchronization (so a fitting step can be captured in a graph):
//   1. prepare_kernels   one thread per (image, kernel): pack mu / A_sym / validity, the
//                        dual-conic screen rectangle in 16x16 tiles, per-tile counts (atomics).
//   2. cub scan          per-tile offsets into one fixed-capacity list buffer.
//   3. fill_tile_lists   kernel ids into their tiles' segments (order is irrelevant: the slot
//                        selection is by (depth, index), a total order).
//   4. render_tiles      one CTA per (image, tile), one thread per pixel: the tile's kernels
//                        stream through shared memory in chunks; each pixel keeps its K nearest
//                        candidates in registers, composites (K x K erf) and stages its slots in
//                        shared memory; then warps gather features channel-parallel (float4).
//   If the lists overflow their capacity (detected on the device), every tile falls back to
//   scanning all kernels of its image against their rectangles: slower, never truncated.
// Backward:
//   render_backward_tiles recomputes each pixel's slots from the saved indices, the dot products
//   <dL/dF, phi> channel-parallel, the compositing VJP and the per-(ray, kernel) VJP; the 9
//   per-kernel sums (render_math.h) are reduced in a shared-memory hash table per tile and
//   flushed with one global atomic per (tile, kernel, component). Deterministic mode instead
//   writes one contribution per slot and reduces them in slot order through a kernel-major sort.
//   Feature gradients and splat use that kernel-major sort as well (warp per kernel).
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAStream.h>
#include <c10/cuda/CUDAGuard.h>
#include <torch/library.h>

#include <cub/cub.cuh>
#include <algorithm>
#include <climits>
#include <cstdlib>
#include <type_traits>

#include "../common/checks.h"
#include "render.h"
#include "render_math.h"

namespace nbf {
namespace {

constexpr int kTile = 16;
constexpr int kThreads = kTile * kTile;
constexpr int kWarps = kThreads / 32;
constexpr int kHashSize = 512;  // per-tile table of distinct kernels in the geometry backward
constexpr int kHashProbes = 32;
constexpr int kGeo = 9;  // v (3) and g_A (6) per kernel

struct alignas(16) GpuKernel {
  float mx, my, mz, valid;
  float axx, axy, axz, ayy;
  float ayz, azz, pad0, pad1;
};

__device__ __forceinline__ Vec3<float> kernel_mu(const GpuKernel& k) { return {k.mx, k.my, k.mz}; }
__device__ __forceinline__ Sym3<float> kernel_a(const GpuKernel& k) { return {k.axx, k.axy, k.axz, k.ayy, k.ayz, k.azz}; }

// ------------------------------------------------------------------------------ forward kernels

__global__ void prepare_kernels(const float* __restrict__ means, const float* __restrict__ prec,
                                const float* __restrict__ intr, int B, int N, int H, int W, int tiles_x, int tiles_y,
                                float cutoff, bool binning, GpuKernel* __restrict__ packed, int4* __restrict__ rects,
                                unsigned long long* __restrict__ tile_counts) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= (long long)B * N) return;
  const int b = int(i / N);
  const Vec3<float> mu = {means[3 * i], means[3 * i + 1], means[3 * i + 2]};
  const Sym3<float> a = symmetric_part(prec + 9 * i);
  const bool valid = kernel_valid(mu, a);
  packed[i] = {mu.x, mu.y, mu.z, valid ? 1.f : 0.f, a.xx, a.xy, a.xz, a.yy, a.yz, a.zz, 0.f, 0.f};
  int4 r = make_int4(0, 0, -1, -1);
  if (valid) {
    if (!binning) {
      r = make_int4(0, 0, tiles_x - 1, tiles_y - 1);
    } else {
      const float* in = intr + 4 * b;
      const PixelRect px = kernel_pixel_rect({double(mu.x), double(mu.y), double(mu.z)},
                                             {double(a.xx), double(a.xy), double(a.xz), double(a.yy), double(a.yz), double(a.zz)},
                                             double(cutoff), in[0], in[1], in[2], in[3], H, W);
      if (px.x0 <= px.x1 && px.y0 <= px.y1) r = make_int4(px.x0 / kTile, px.y0 / kTile, px.x1 / kTile, px.y1 / kTile);
    }
  }
  rects[i] = r;
  if (tile_counts) {
    const long long base = (long long)b * tiles_x * tiles_y;
    for (int ty = r.y; ty <= r.w; ++ty)
      for (int tx = r.x; tx <= r.z; ++tx) atomicAdd(tile_counts + base + ty * tiles_x + tx, 1ull);
  }
}

__global__ void fill_tile_lists(const int4* __restrict__ rects, int B, int N, int tiles_x, int tiles_y,
                                const unsigned long long* __restrict__ offsets, unsigned long long* __restrict__ cursor,
                                int* __restrict__ lists, long long capacity) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= (long long)B * N) return;
  const int4 r = rects[i];
  const long long base = (i / N) * (long long)tiles_x * tiles_y;
  for (int ty = r.y; ty <= r.w; ++ty)
    for (int tx = r.x; tx <= r.z; ++tx) {
      const long long t = base + ty * tiles_x + tx;
      const unsigned long long pos = offsets[t] + atomicAdd(cursor + t, 1ull);
      if (pos < (unsigned long long)capacity) lists[pos] = int(i % N);
    }
}

struct TileLists {
  const unsigned long long* offsets;  // [B * T] exclusive scan of counts
  const unsigned long long* counts;   // [B * T]
  const int* lists;
  long long capacity;
  bool enabled;
};

// Keep, per pixel, the nearest candidates among the tile's kernels (streamed through shared
// memory in chunks of kThreads); returns the number of occupied slots among the first K.
template <int CAP>
__device__ int select_tile(const GpuKernel* __restrict__ packed, const int4* __restrict__ rects, const TileLists& tl,
                           int b, int N, int T, int tile, int tx, int ty, bool inside, const Vec3<float>& d, int K,
                           float cutoff, float near, float (&keys)[CAP], int (&ids)[CAP]) {
  __shared__ GpuKernel chunk[kThreads];
  __shared__ int chunk_ids[kThreads];
  __shared__ int chunk_n;
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    keys[j] = INFINITY;
    ids[j] = INT_MAX;
  }
  const long long last = (long long)gridDim.z * T - 1;
  const bool use_lists = tl.enabled && tl.offsets[last] + tl.counts[last] <= (unsigned long long)tl.capacity;
  const long long begin = use_lists ? (long long)tl.offsets[(long long)b * T + tile] : 0;
  const long long count = use_lists ? (long long)tl.counts[(long long)b * T + tile] : N;
  const GpuKernel* img = packed + (long long)b * N;
  for (long long c0 = 0; c0 < count; c0 += kThreads) {
    if (threadIdx.x == 0) chunk_n = 0;
    __syncthreads();
    const long long c = c0 + threadIdx.x;
    if (c < count) {
      const int id = use_lists ? tl.lists[begin + c] : int(c);
      bool take = true;
      if (!use_lists) {
        const int4 r = rects[(long long)b * N + id];
        take = tx >= r.x && tx <= r.z && ty >= r.y && ty <= r.w;
      }
      if (take) {
        const int slot = atomicAdd(&chunk_n, 1);
        chunk[slot] = img[id];
        chunk_ids[slot] = id;
      }
    }
    __syncthreads();
    const int m = chunk_n;
    if (inside) {
      for (int j = 0; j < m; ++j) {
        const GpuKernel kn = chunk[j];
        const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
        const int id = chunk_ids[j];
        if (is_candidate(rk, cutoff, near) && slot_less(rk.l, id, keys[CAP - 1], ids[CAP - 1]))
          insert_slot(keys, ids, rk.l, id);
      }
    }
    __syncthreads();
  }
  int n = 0;
#pragma unroll
  for (int j = 0; j < CAP; ++j)
    if (j < K && ids[j] != INT_MAX) n = j + 1;
  return n;
}

// Lanes of a warp split into groups of `lpp` lanes, one pixel per group; each lane owns
// channels [4 * (lane % lpp) + 4 * lpp * t] (float4 when D % 4 == 0, else scalar channels).
struct GatherLayout {
  int lpp;  // lanes per pixel: power of two in 1..32
  bool vec4;
};

__device__ __forceinline__ void gather_pixel_features(const float* __restrict__ feats, int D, int np,
                                                      const float* sw, const int* sid, float* __restrict__ dst,
                                                      int sub, const GatherLayout& g) {
  if (g.vec4) {
    for (int c = 4 * sub; c < D; c += 4 * g.lpp) {
      float4 acc = make_float4(0.f, 0.f, 0.f, 0.f);
      for (int m = 0; m < np; ++m) {
        const float wt = sw[m];
        const float4 v = __ldg(reinterpret_cast<const float4*>(feats + (long long)sid[m] * D + c));
        acc.x += wt * v.x, acc.y += wt * v.y, acc.z += wt * v.z, acc.w += wt * v.w;
      }
      *reinterpret_cast<float4*>(dst + c) = acc;
    }
  } else {
    for (int c = sub; c < D; c += g.lpp) {
      float acc = 0.f;
      for (int m = 0; m < np; ++m) acc += sw[m] * __ldg(feats + (long long)sid[m] * D + c);
      dst[c] = acc;
    }
  }
}

template <int CAP>
__global__ void __launch_bounds__(kThreads) render_tiles(
    const GpuKernel* __restrict__ packed, const int4* __restrict__ rects, TileLists tl, const float* __restrict__ intr,
    const float* __restrict__ feats, bool shared_feats, int N, int H, int W, int D, int K, int tiles_x, float cutoff,
    float near, float absorptivity, GatherLayout gl, float* __restrict__ out_f, float* __restrict__ out_w,
    int* __restrict__ out_i) {
  extern __shared__ unsigned char smem[];
  float* sw = reinterpret_cast<float*>(smem);       // [kThreads * K]
  int* sid = reinterpret_cast<int*>(sw + kThreads * K);  // [kThreads * K]
  int* sn = sid + kThreads * K;                      // [kThreads]
  const int b = blockIdx.z, tx = blockIdx.x, ty = blockIdx.y, T = tiles_x * gridDim.y;
  const int row = ty * kTile + threadIdx.x / kTile, col = tx * kTile + threadIdx.x % kTile;
  const bool inside = row < H && col < W;
  const float* in = intr + 4 * b;
  const Vec3<float> d = pixel_ray(row, col, in[0], in[1], in[2], in[3]);
  float keys[CAP];
  int ids[CAP];
  const int n = select_tile<CAP>(packed, rects, tl, b, N, T, ty * tiles_x + tx, tx, ty, inside, d, K, cutoff, near,
                                 keys, ids);
  float s[CAP], l[CAP], q[CAP], w[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    if (j < n) {
      const GpuKernel kn = packed[(long long)b * N + ids[j]];
      const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
      s[j] = rk.s, l[j] = rk.l, q[j] = rk.q;
    } else {
      s[j] = 1.f, l[j] = 0.f, q[j] = 0.f;
    }
  }
  composite<float, CAP>(n, s, l, q, absorptivity, w);
  const long long pix = ((long long)b * H + row) * W + col;
  if (inside) {
#pragma unroll
    for (int j = 0; j < CAP; ++j) {
      if (j < K) {
        out_w[pix * K + j] = j < n ? w[j] : 0.f;
        out_i[pix * K + j] = j < n ? ids[j] : -1;
        sw[threadIdx.x * K + j] = j < n ? w[j] : 0.f;
        sid[threadIdx.x * K + j] = j < n ? ids[j] : 0;
      }
    }
  }
  sn[threadIdx.x] = inside ? n : -1;
  __syncthreads();
  // Channel-parallel feature gather: coalesced reads of feature rows and writes of pixels.
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, ppw = 32 / gl.lpp;
  const float* fb = feats + (shared_feats ? 0 : (long long)b * N * D);
  for (int p = warp * ppw + lane / gl.lpp; p < kThreads; p += kWarps * ppw) {
    const int np = sn[p];
    if (np < 0) continue;
    const int prow = ty * kTile + p / kTile, pcol = tx * kTile + p % kTile;
    float* dst = out_f + (((long long)b * H + prow) * W + pcol) * D;
    gather_pixel_features(fb, D, np, sw + p * K, sid + p * K, dst, lane % gl.lpp, gl);
  }
}

// ------------------------------------------------------------------------------ backward kernels

struct BackwardArgs {
  const GpuKernel* packed;
  const float* intr;
  const float* feats;
  bool shared_feats;
  const int* indices;
  const float* g_f;     // [B, H, W, D] or null
  const float* g_w_in;  // [B, H, W, K] or null
  int N, H, W, D, K, tiles_x;
  float absorptivity;
  bool geometry;
  GatherLayout gl;
  float* acc;      // [B * N, 9] (atomic mode) or null
  float* contrib;  // [B * H * W * K, 9] (deterministic mode) or null
  float* wbuf;     // [B * H * W * K] slot weights for the feature gradient, or null
};

// Adds one kernel's 9 sums to the tile's shared table, or straight to global memory when the
// table has no room for it.
__device__ __forceinline__ void hash_add(int* hkeys, float* hvals, float* global_acc, int id, const float (&g)[kGeo]) {
  unsigned h = (unsigned(id) * 2654435761u) & (kHashSize - 1);
  for (int probe = 0; probe < kHashProbes; ++probe) {
    const int prev = atomicCAS(hkeys + h, -1, id);
    if (prev == -1 || prev == id) {
#pragma unroll
      for (int t = 0; t < kGeo; ++t) atomicAdd(hvals + t * kHashSize + h, g[t]);
      return;
    }
    h = (h + 1) & (kHashSize - 1);
  }
#pragma unroll
  for (int t = 0; t < kGeo; ++t) atomicAdd(global_acc + (long long)id * kGeo + t, g[t]);
}

template <int CAP>
__global__ void __launch_bounds__(kThreads) render_backward_tiles(BackwardArgs a) {
  extern __shared__ unsigned char smem[];
  int* hkeys = reinterpret_cast<int*>(smem);                  // [kHashSize]
  float* hvals = reinterpret_cast<float*>(hkeys + kHashSize);  // [9, kHashSize]
  float* gdot = hvals + kGeo * kHashSize;                      // [kThreads * K]
  int* sid = reinterpret_cast<int*>(gdot + kThreads * a.K);    // [kThreads * K]
  int* sn = sid + kThreads * a.K;                              // [kThreads]
  const int b = blockIdx.z, tx = blockIdx.x, ty = blockIdx.y;
  const int row = ty * kTile + threadIdx.x / kTile, col = tx * kTile + threadIdx.x % kTile;
  const bool inside = row < a.H && col < a.W;
  const long long pix = ((long long)b * a.H + row) * a.W + col;
  const float* in = a.intr + 4 * b;
  const Vec3<float> d = pixel_ray(row, col, in[0], in[1], in[2], in[3]);
  const GpuKernel* img = a.packed + (long long)b * a.N;
  const bool atomic_mode = a.acc != nullptr;
  for (int e = threadIdx.x; e < kHashSize; e += kThreads) {
    hkeys[e] = -1;
#pragma unroll
    for (int t = 0; t < kGeo; ++t) hvals[t * kHashSize + e] = 0.f;
  }
  int ids[CAP];
  int n = 0;
  float s[CAP], l[CAP], q[CAP], w[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    ids[j] = (inside && j < a.K) ? a.indices[pix * a.K + j] : -1;
    if (ids[j] >= 0 && ids[j] < a.N && n == j) {
      const GpuKernel kn = img[ids[j]];
      const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
      s[j] = rk.s, l[j] = rk.l, q[j] = rk.q;
      n = j + 1;
    } else {
      s[j] = 1.f, l[j] = 0.f, q[j] = 0.f;
    }
  }
  composite<float, CAP>(n, s, l, q, a.absorptivity, w);
  if (a.wbuf && inside) {
#pragma unroll
    for (int j = 0; j < CAP; ++j)
      if (j < a.K) a.wbuf[pix * a.K + j] = j < n ? w[j] : 0.f;
  }
  if (!a.geometry) return;  // uniform across the block: no barrier below is skipped by some threads only
#pragma unroll
  for (int j = 0; j < CAP; ++j)
    if (j < a.K) sid[threadIdx.x * a.K + j] = j < n ? ids[j] : 0;
  sn[threadIdx.x] = n;
  __syncthreads();
  // <dL/dF(pixel), phi[id]> per slot, channel-parallel with a reduction over the pixel's lanes.
  if (a.g_f) {
    const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, ppw = 32 / a.gl.lpp, sub = lane % a.gl.lpp;
    const float* fb = a.feats + (a.shared_feats ? 0 : (long long)b * a.N * a.D);
    for (int p0 = warp * ppw; p0 < kThreads; p0 += kWarps * ppw) {
      const int p = p0 + lane / a.gl.lpp;
      const int prow = ty * kTile + p / kTile, pcol = tx * kTile + p % kTile;
      const bool pin = prow < a.H && pcol < a.W;
      const int np = pin ? sn[p] : 0;
      const float* gf = a.g_f + (((long long)b * a.H + prow) * a.W + pcol) * a.D;
      int np_max = np;  // the lanes of a warp iterate together for the shuffles
      for (int o = 16; o > 0; o >>= 1) np_max = max(np_max, __shfl_xor_sync(0xffffffffu, np_max, o));
      for (int m = 0; m < np_max; ++m) {
        float part = 0.f;
        if (m < np) {
          const float* phi = fb + (long long)sid[p * a.K + m] * a.D;
          if (a.gl.vec4) {
            for (int c = 4 * sub; c < a.D; c += 4 * a.gl.lpp) {
              const float4 u = __ldg(reinterpret_cast<const float4*>(gf + c));
              const float4 v = __ldg(reinterpret_cast<const float4*>(phi + c));
              part += u.x * v.x + u.y * v.y + u.z * v.z + u.w * v.w;
            }
          } else {
            for (int c = sub; c < a.D; c += a.gl.lpp) part += __ldg(gf + c) * __ldg(phi + c);
          }
        }
        for (int o = a.gl.lpp / 2; o > 0; o >>= 1) part += __shfl_xor_sync(0xffffffffu, part, o);
        if (m < np && sub == 0) gdot[p * a.K + m] = part;
      }
    }
  }
  __syncthreads();
  if (inside && n > 0) {
    float g_w[CAP], g_s[CAP], g_l[CAP], g_q[CAP];
#pragma unroll
    for (int j = 0; j < CAP; ++j) {
      float g = 0.f;
      if (j < n) {
        if (a.g_w_in) g += a.g_w_in[pix * a.K + j];
        if (a.g_f) g += gdot[threadIdx.x * a.K + j];
      }
      g_w[j] = g;
    }
    composite_vjp<float, CAP>(n, s, l, q, w, g_w, a.absorptivity, g_s, g_l, g_q);
#pragma unroll
    for (int j = 0; j < CAP; ++j) {
      if (j < n) {
        const GpuKernel kn = img[ids[j]];
        const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
        const KernelGrad<float> kg = ray_kernel_vjp(d, rk, g_s[j], g_l[j], g_q[j]);
        const float g[kGeo] = {kg.v.x, kg.v.y, kg.v.z, kg.a.xx, kg.a.xy, kg.a.xz, kg.a.yy, kg.a.yz, kg.a.zz};
        if (atomic_mode) {
          hash_add(hkeys, hvals, a.acc + (long long)b * a.N * kGeo, ids[j], g);
        } else {
          float* c = a.contrib + (pix * a.K + j) * kGeo;
#pragma unroll
          for (int t = 0; t < kGeo; ++t) c[t] = g[t];
        }
      }
    }
  }
  if (!atomic_mode) return;
  __syncthreads();
  for (int e = threadIdx.x; e < kHashSize; e += kThreads) {
    const int id = hkeys[e];
    if (id < 0) continue;
    float* dst = a.acc + ((long long)b * a.N + id) * kGeo;
#pragma unroll
    for (int t = 0; t < kGeo; ++t) atomicAdd(dst + t, hvals[t * kHashSize + e]);
  }
}

// grad_means = A_sym v and grad_precisions = g_A from the 9 sums of each kernel. An invalid
// kernel is never selected: its gradient stays zero (A v would be 0 * inf there).
__device__ __forceinline__ void write_geometry(const GpuKernel& kn, const float (&acc)[kGeo], float* g_mu, float* g_a) {
  if (kn.valid == 0.f) return;  // outputs are zero-initialized
  const Vec3<float> gm = mul(kernel_a(kn), Vec3<float>{acc[0], acc[1], acc[2]});
  g_mu[0] = gm.x, g_mu[1] = gm.y, g_mu[2] = gm.z;
  const float full[9] = {acc[3], acc[4], acc[5], acc[4], acc[6], acc[7], acc[5], acc[7], acc[8]};
#pragma unroll
  for (int e = 0; e < 9; ++e) g_a[e] = full[e];
}

__global__ void finalize_geometry(const GpuKernel* __restrict__ packed, const float* __restrict__ acc, long long rows,
                                  float* __restrict__ g_mu, float* __restrict__ g_a) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= rows) return;
  float v[kGeo];
#pragma unroll
  for (int t = 0; t < kGeo; ++t) v[t] = acc[i * kGeo + t];
  write_geometry(packed[i], v, g_mu + 3 * i, g_a + 9 * i);
}

// ------------------------------------------------------------------------------ kernel-major sort

// key of a slot: its row (image * N + kernel, or kernel alone when summing over images), or
// `rows` (sorted last) for an empty or out-of-range slot.
__global__ void slot_keys(const int* __restrict__ indices, long long slots, long long per_image, int N, bool by_kernel,
                          int rows, int* __restrict__ keys, int* __restrict__ values, int* __restrict__ counts) {
  const long long e = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (e >= slots) return;
  const int id = indices[e];
  int key = rows;
  if (id >= 0 && id < N) key = by_kernel ? id : int(e / per_image) * N + id;
  keys[e] = key;
  values[e] = int(e);
  if (key < rows) atomicAdd(counts + key, 1);
}

struct Segments {
  at::Tensor values;   // [slots] int32 slot ids grouped by row, ascending within a row
  at::Tensor offsets;  // [rows + 1] int32
};

Segments kernel_major_cuda(const at::Tensor& indices, int N, bool by_kernel, cudaStream_t stream) {
  const long long slots = indices.numel();
  const long long per_image = slots / std::max<int64_t>(indices.size(0), 1);
  const int rows = by_kernel ? N : int(indices.size(0) * N);
  TORCH_CHECK_VALUE(slots < INT_MAX && (long long)indices.size(0) * N < INT_MAX, "too many slots or kernels for int32");
  auto iopts = indices.options().dtype(at::kInt);
  at::Tensor keys = at::empty({slots}, iopts), vals = at::empty({slots}, iopts);
  at::Tensor keys_out = at::empty({slots}, iopts), vals_out = at::empty({slots}, iopts);
  at::Tensor counts = at::zeros({rows + 1}, iopts), offsets = at::empty({rows + 1}, iopts);
  const int threads = 256;
  if (slots > 0) {
    slot_keys<<<int((slots + threads - 1) / threads), threads, 0, stream>>>(
        indices.data_ptr<int>(), slots, per_image, N, by_kernel, rows, keys.data_ptr<int>(), vals.data_ptr<int>(),
        counts.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  int end_bit = 1;
  while ((1ll << end_bit) <= rows) ++end_bit;
  size_t sort_bytes = 0, scan_bytes = 0;
  cub::DeviceRadixSort::SortPairs(nullptr, sort_bytes, keys.data_ptr<int>(), keys_out.data_ptr<int>(),
                                  vals.data_ptr<int>(), vals_out.data_ptr<int>(), int(slots), 0, end_bit, stream);
  cub::DeviceScan::ExclusiveSum(nullptr, scan_bytes, counts.data_ptr<int>(), offsets.data_ptr<int>(), rows + 1, stream);
  at::Tensor temp = at::empty({int64_t(std::max(sort_bytes, scan_bytes)) + 1}, indices.options().dtype(at::kByte));
  if (slots > 0)
    C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp.data_ptr(), sort_bytes, keys.data_ptr<int>(),
                                                   keys_out.data_ptr<int>(), vals.data_ptr<int>(),
                                                   vals_out.data_ptr<int>(), int(slots), 0, end_bit, stream));
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(temp.data_ptr(), scan_bytes, counts.data_ptr<int>(),
                                               offsets.data_ptr<int>(), rows + 1, stream));
  return {vals_out, offsets};
}

// One warp per row: sums over its slots of w * image_features[pixel] (channels across lanes),
// and of w. Rows are kernels (or image x kernel); slot order within a row is fixed.
__global__ void reduce_features(const int* __restrict__ values, const int* __restrict__ offsets, int rows, int K,
                                const float* __restrict__ weights, const float* __restrict__ img, int D,
                                float* __restrict__ sums, float* __restrict__ wsums) {
  const long long row = (blockIdx.x * (long long)blockDim.x + threadIdx.x) / 32;
  const int lane = threadIdx.x % 32;
  if (row >= rows) return;
  const int lo = offsets[row], hi = offsets[row + 1];
  for (int c0 = 0; c0 < D; c0 += 32 * 4) {
    float acc[4] = {0.f, 0.f, 0.f, 0.f};
    for (int e = lo; e < hi; ++e) {
      const int slot = values[e];
      const float wt = weights[slot];
      const float* f = img + (long long)(slot / K) * D;
#pragma unroll
      for (int u = 0; u < 4; ++u) {
        const int c = c0 + u * 32 + lane;
        if (c < D) acc[u] += wt * __ldg(f + c);
      }
    }
#pragma unroll
    for (int u = 0; u < 4; ++u) {
      const int c = c0 + u * 32 + lane;
      if (c < D) sums[row * D + c] = acc[u];
    }
  }
  if (wsums && lane == 0) {
    float t = 0.f;
    for (int e = lo; e < hi; ++e) t += weights[values[e]];
    wsums[row] = t;
  }
}

// Deterministic geometry reduction: one thread per (image, kernel) sums its slots in order.
__global__ void reduce_geometry(const int* __restrict__ values, const int* __restrict__ offsets, long long rows,
                                const float* __restrict__ contrib, const GpuKernel* __restrict__ packed,
                                float* __restrict__ g_mu, float* __restrict__ g_a) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= rows) return;
  float acc[kGeo] = {0.f};
  for (int e = offsets[i]; e < offsets[i + 1]; ++e) {
    const float* c = contrib + (long long)values[e] * kGeo;
#pragma unroll
    for (int t = 0; t < kGeo; ++t) acc[t] += c[t];
  }
  write_geometry(packed[i], acc, g_mu + 3 * i, g_a + 9 * i);
}

// ------------------------------------------------------------------------------ host side

template <typename F>
void dispatch_cap(int k, F&& f) {
  if (k <= 1) f(std::integral_constant<int, 1>{});
  else if (k <= 4) f(std::integral_constant<int, 4>{});
  else if (k <= 10) f(std::integral_constant<int, 10>{});
  else if (k <= 16) f(std::integral_constant<int, 16>{});
  else f(std::integral_constant<int, 32>{});
}

GatherLayout gather_layout(int64_t d) {
  const bool vec4 = d % 4 == 0;
  const int64_t units = vec4 ? d / 4 : d;
  int lpp = 1;
  while (lpp < 32 && lpp < units) lpp *= 2;
  return {lpp, vec4};
}

void check_cuda_inputs(const at::Tensor& means) {
  TORCH_CHECK_VALUE(means.is_cuda(), "expected CUDA tensors");
  TORCH_CHECK_VALUE(means.scalar_type() == at::kFloat,
                    "the CUDA kernels take float32 (got ", means.scalar_type(), "); use render_reference for float64");
}

long long list_capacity(long long b, long long n, long long tiles) {
  if (const char* env = std::getenv("NBF_CUDA_LIST_CAPACITY")) return std::max(1ll, std::atoll(env));
  return std::min<long long>(std::max<long long>(1ll << 20, 8 * b * n + 2 * b * tiles), 1ll << 28);
}

struct Packed {
  at::Tensor kernels, rects;
};

Packed pack_cuda(const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& intrinsics, int H, int W,
                 int tiles_x, int tiles_y, float cutoff, bool binning, unsigned long long* tile_counts,
                 cudaStream_t stream) {
  const int64_t b = means.size(0), n = means.size(1);
  Packed p;
  p.kernels = at::empty({b * n * int64_t(sizeof(GpuKernel) / sizeof(float))}, means.options());
  p.rects = at::empty({b * n * 4}, means.options().dtype(at::kInt));
  if (b * n == 0) return p;
  const int threads = 256;
  prepare_kernels<<<int((b * n + threads - 1) / threads), threads, 0, stream>>>(
      means.data_ptr<float>(), precisions.data_ptr<float>(), intrinsics.data_ptr<float>(), int(b), int(n), H, W,
      tiles_x, tiles_y, cutoff, binning, reinterpret_cast<GpuKernel*>(p.kernels.data_ptr<float>()),
      reinterpret_cast<int4*>(p.rects.data_ptr<int>()), tile_counts);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return p;
}

template <typename Kernel>
void allow_smem(Kernel kernel, size_t bytes) {
  if (bytes > 48 * 1024) C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, int(bytes)));
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> render_forward_cuda(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    int64_t height, int64_t width, int64_t max_kernels, double cutoff, double near, double absorptivity,
    int64_t /*tile_size: fixed at 16 on CUDA*/, bool binning) {
  const int64_t dim = check_render_inputs(means, precisions, features, intrinsics);
  check_render_sizes(height, width, max_kernels, cutoff);
  check_cuda_inputs(means);
  const c10::cuda::CUDAGuard guard(means.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t b = means.size(0), n = means.size(1);
  const int H = int(height), W = int(width), K = int(max_kernels), D = int(dim);
  auto opts = means.options();
  at::Tensor out_f = at::empty({b, H, W, dim}, opts);
  at::Tensor out_w = at::empty({b, H, W, K}, opts);
  at::Tensor out_i = at::empty({b, H, W, K}, opts.dtype(at::kInt));
  if (b == 0) return {out_f, out_w, out_i};
  const int tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int64_t tiles = b * tiles_x * tiles_y;
  auto lopts = opts.dtype(at::kLong);
  at::Tensor counts = at::zeros({tiles}, lopts), offsets = at::empty({tiles}, lopts), cursor = at::zeros({tiles}, lopts);
  auto* counts_p = reinterpret_cast<unsigned long long*>(counts.data_ptr<int64_t>());
  auto* offsets_p = reinterpret_cast<unsigned long long*>(offsets.data_ptr<int64_t>());
  const Packed p = pack_cuda(means, precisions, intrinsics, H, W, tiles_x, tiles_y, float(cutoff), binning,
                             binning ? counts_p : nullptr, stream);
  const long long capacity = binning ? list_capacity(b, n, tiles) : 1;
  at::Tensor lists = at::empty({capacity}, opts.dtype(at::kInt));
  if (binning && n > 0) {
    size_t bytes = 0;
    cub::DeviceScan::ExclusiveSum(nullptr, bytes, counts_p, offsets_p, int(tiles), stream);
    at::Tensor temp = at::empty({int64_t(bytes) + 1}, opts.dtype(at::kByte));
    C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(temp.data_ptr(), bytes, counts_p, offsets_p, int(tiles), stream));
    const int threads = 256;
    fill_tile_lists<<<int((b * n + threads - 1) / threads), threads, 0, stream>>>(
        reinterpret_cast<const int4*>(p.rects.data_ptr<int>()), int(b), int(n), tiles_x, tiles_y, offsets_p,
        reinterpret_cast<unsigned long long*>(cursor.data_ptr<int64_t>()), lists.data_ptr<int>(), capacity);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  const TileLists tl = {offsets_p, counts_p, lists.data_ptr<int>(), capacity, binning && n > 0};
  const GatherLayout gl = gather_layout(dim);
  const size_t smem = size_t(kThreads) * K * (sizeof(float) + sizeof(int)) + kThreads * sizeof(int);
  const dim3 grid(tiles_x, tiles_y, int(b));
  dispatch_cap(K, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    allow_smem(render_tiles<CAP>, smem);
    render_tiles<CAP><<<grid, kThreads, smem, stream>>>(
        reinterpret_cast<const GpuKernel*>(p.kernels.data_ptr<float>()),
        reinterpret_cast<const int4*>(p.rects.data_ptr<int>()), tl, intrinsics.data_ptr<float>(),
        features.data_ptr<float>(), features.dim() == 2, int(n), H, W, D, K, tiles_x, float(cutoff), float(near),
        float(absorptivity), gl, out_f.data_ptr<float>(), out_w.data_ptr<float>(), out_i.data_ptr<int>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {out_f, out_w, out_i};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> render_backward_cuda(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    const at::Tensor& indices, const std::optional<at::Tensor>& grad_features_out,
    const std::optional<at::Tensor>& grad_weights, double absorptivity, bool features_grad, bool geometry_grad,
    bool deterministic) {
  const int64_t dim = check_render_inputs(means, precisions, features, intrinsics);
  check_cuda_inputs(means);
  const int64_t b = means.size(0), n = means.size(1);
  check_slots(indices, b, indices.size(1), indices.size(2));
  const c10::cuda::CUDAGuard guard(means.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const bool has_gf = grad_features_out.has_value() && grad_features_out->defined();
  const bool has_gw = grad_weights.has_value() && grad_weights->defined();
  const int H = int(indices.size(1)), W = int(indices.size(2)), K = int(indices.size(3));
  if (has_gf) {
    TORCH_CHECK_VALUE(grad_features_out->sizes() == at::IntArrayRef({b, H, W, dim}), "grad_features_out must be [B, H, W, D]");
    NBF_CHECK_CONTIGUOUS(*grad_features_out);
  }
  if (has_gw) {
    TORCH_CHECK_VALUE(grad_weights->sizes() == indices.sizes(), "grad_weights must be [B, H, W, K]");
    NBF_CHECK_CONTIGUOUS(*grad_weights);
  }
  auto opts = means.options();
  at::Tensor g_means = geometry_grad ? at::zeros_like(means) : at::empty({0}, opts);
  at::Tensor g_prec = geometry_grad ? at::zeros_like(precisions) : at::empty({0}, opts);
  at::Tensor g_feats = features_grad ? at::zeros_like(features) : at::empty({0}, opts);
  if (b == 0 || n == 0 || (!has_gf && !has_gw) || (!geometry_grad && !(features_grad && has_gf)))
    return {g_means, g_prec, g_feats};
  const int tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const Packed p = pack_cuda(means, precisions, intrinsics, H, W, tiles_x, tiles_y, 1.f, false, nullptr, stream);
  const int64_t slots = b * H * W * K;
  const bool want_w = features_grad && has_gf;
  at::Tensor acc = geometry_grad && !deterministic ? at::zeros({b * n, kGeo}, opts) : at::Tensor();
  at::Tensor contrib = geometry_grad && deterministic ? at::empty({slots, kGeo}, opts) : at::Tensor();
  at::Tensor wbuf = want_w ? at::empty({slots}, opts) : at::Tensor();
  BackwardArgs args;
  args.packed = reinterpret_cast<const GpuKernel*>(p.kernels.data_ptr<float>());
  args.intr = intrinsics.data_ptr<float>();
  args.feats = features.data_ptr<float>();
  args.shared_feats = features.dim() == 2;
  args.indices = indices.data_ptr<int>();
  args.g_f = has_gf ? grad_features_out->data_ptr<float>() : nullptr;
  args.g_w_in = has_gw ? grad_weights->data_ptr<float>() : nullptr;
  args.N = int(n), args.H = H, args.W = W, args.D = int(dim), args.K = K, args.tiles_x = tiles_x;
  args.absorptivity = float(absorptivity);
  args.geometry = geometry_grad;
  args.gl = gather_layout(dim);
  args.acc = acc.defined() ? acc.data_ptr<float>() : nullptr;
  args.contrib = contrib.defined() ? contrib.data_ptr<float>() : nullptr;
  args.wbuf = want_w ? wbuf.data_ptr<float>() : nullptr;
  const size_t smem = size_t(kHashSize) * (sizeof(int) + kGeo * sizeof(float)) +
                      size_t(kThreads) * K * (sizeof(float) + sizeof(int)) + kThreads * sizeof(int);
  const dim3 grid(tiles_x, tiles_y, int(b));
  dispatch_cap(K, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    allow_smem(render_backward_tiles<CAP>, smem);
    render_backward_tiles<CAP><<<grid, kThreads, smem, stream>>>(args);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  const int threads = 256;
  if (geometry_grad && !deterministic) {
    finalize_geometry<<<int((b * n + threads - 1) / threads), threads, 0, stream>>>(
        args.packed, acc.data_ptr<float>(), b * n, g_means.data_ptr<float>(), g_prec.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  } else if (geometry_grad) {
    const Segments seg = kernel_major_cuda(indices, int(n), false, stream);
    reduce_geometry<<<int((b * n + threads - 1) / threads), threads, 0, stream>>>(
        seg.values.data_ptr<int>(), seg.offsets.data_ptr<int>(), b * n, contrib.data_ptr<float>(), args.packed,
        g_means.data_ptr<float>(), g_prec.data_ptr<float>());
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  if (want_w) {
    const bool shared = features.dim() == 2;
    const Segments seg = kernel_major_cuda(indices, int(n), shared, stream);
    const int rows = shared ? int(n) : int(b * n);
    reduce_features<<<int((int64_t(rows) * 32 + threads - 1) / threads), threads, 0, stream>>>(
        seg.values.data_ptr<int>(), seg.offsets.data_ptr<int>(), rows, K, wbuf.data_ptr<float>(),
        grad_features_out->data_ptr<float>(), int(dim), g_feats.data_ptr<float>(), nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  }
  return {g_means, g_prec, g_feats};
}

std::tuple<at::Tensor, at::Tensor> splat_forward_cuda(const at::Tensor& indices, const at::Tensor& weights,
                                                      const at::Tensor& image_features, int64_t num_kernels) {
  check_slots(indices, indices.size(0), indices.size(1), indices.size(2));
  check_cuda_inputs(weights);
  TORCH_CHECK_VALUE(weights.sizes() == indices.sizes(), "weights must have the shape of indices");
  TORCH_CHECK_VALUE(image_features.dim() == 4 && image_features.size(0) == indices.size(0) &&
                        image_features.size(1) == indices.size(1) && image_features.size(2) == indices.size(2),
                    "image_features must be [B, H, W, D]");
  TORCH_CHECK_VALUE(image_features.scalar_type() == at::kFloat, "image_features must be float32");
  NBF_CHECK_CONTIGUOUS(weights);
  NBF_CHECK_CONTIGUOUS(image_features);
  const c10::cuda::CUDAGuard guard(weights.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t b = indices.size(0), dim = image_features.size(3);
  at::Tensor sums = at::zeros({b, num_kernels, dim}, weights.options());
  at::Tensor wsums = at::zeros({b, num_kernels}, weights.options());
  if (b == 0 || num_kernels == 0) return {sums, wsums};
  const Segments seg = kernel_major_cuda(indices, int(num_kernels), false, stream);
  const int rows = int(b * num_kernels), threads = 256;
  reduce_features<<<int((int64_t(rows) * 32 + threads - 1) / threads), threads, 0, stream>>>(
      seg.values.data_ptr<int>(), seg.offsets.data_ptr<int>(), rows, int(indices.size(3)), weights.data_ptr<float>(),
      image_features.data_ptr<float>(), int(dim), sums.data_ptr<float>(), wsums.data_ptr<float>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {sums, wsums};
}

TORCH_LIBRARY_IMPL(nbf, CUDA, m) {
  m.impl("render_forward", &render_forward_cuda);
  m.impl("render_backward", &render_backward_cuda);
  m.impl("splat_forward", &splat_forward_cuda);
}

}  // namespace nbf

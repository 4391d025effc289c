// CUDA backward of the renderer (float32): per-pixel VJP of the compositing and of each
// (ray, kernel) pair (render_math.h), reduced per tile in a shared-memory hash table and
// flushed with one global atomic per (tile, kernel, component); in deterministic mode one
// contribution per slot, summed in slot order through the kernel-major sort.
// Per kernel the reduction carries v (3 sums) for grad_means and g_A (6 more) only when
// grad_precisions is asked for. The slot weights are the forward's (not recomputed). Before the
// shared table, lanes of a warp that hold the same kernel in the same slot in neighbouring
// pixels (runs along a row) sum their values with shuffles, so that one lane per run touches
// the table. Two forms of the tile kernel: render_backward_tiles (slot state in register
// arrays, fully unrolled; K <= 10) and render_backward_columns (in shared-memory columns, rolled
// slot loops; K > 10); see the launch.
#include "cuda_common.cuh"

namespace nbf {
namespace cuda_detail {
// ------------------------------------------------------------------------------ backward kernels

struct BackwardArgs {
  const GpuKernel* packed;
  const float* intr;
  const float* feats;
  bool shared_feats;
  const int* indices;
  const float* weights;  // [B, H, W, K] the forward's slot weights
  const float* g_f;     // [B, H, W, D] or null
  const float* g_w_in;  // [B, H, W, K] or null
  int N, H, W, D, K, tiles_x;
  float absorptivity;
  int geo;         // sums per kernel: 3 (v) or kGeo (v and g_A)
  GatherLayout gl;
  float* acc;      // [B * N, geo] (atomic mode) or null
  float* contrib;  // [B * H * W * K, geo] (deterministic mode) or null
  const int* perm;  // heavy-first tile order (cta_tile) or null
};

// Occupied slots per tile (the backward's work), one CTA per tile, for the heavy-first order.
__global__ void count_tile_slots(const int* __restrict__ indices, int N, int H, int W, int K,
                                 unsigned long long* __restrict__ counts) {
  __shared__ int total;
  if (threadIdx.x == 0) total = 0;
  __syncthreads();
  const int row = blockIdx.y * kTile + tile_dy(threadIdx.x), col = blockIdx.x * kTile + tile_dx(threadIdx.x);
  int n = 0;
  if (row < H && col < W) {
    const int* ids = indices + (((long long)blockIdx.z * H + row) * W + col) * K;
    for (int j = 0; j < K; ++j) n += (ids[j] >= 0 && ids[j] < N);
  }
  for (int o = 16; o > 0; o >>= 1) n += __shfl_xor_sync(0xffffffffu, n, o);
  if ((threadIdx.x & 31) == 0) atomicAdd(&total, n);
  __syncthreads();
  if (threadIdx.x == 0) counts[((long long)blockIdx.z * gridDim.y + blockIdx.y) * gridDim.x + blockIdx.x] = total;
}

// Adds one kernel's geo (3 or 9) sums to the tile's shared table, or straight to global memory
// when the table has no room for it.
__device__ __forceinline__ void hash_add(int* hkeys, float* hvals, float* global_acc, int id, const float (&g)[kGeo],
                                         int geo) {
  unsigned h = (unsigned(id) * 2654435761u) & (kHashSize - 1);
  for (int probe = 0; probe < kHashProbes; ++probe) {
    const int prev = atomicCAS(hkeys + h, -1, id);
    if (prev == -1 || prev == id) {
#pragma unroll
      for (int t = 0; t < kGeo; ++t)
        if (t < geo) atomicAdd(hvals + t * kHashSize + h, g[t]);
      return;
    }
    h = (h + 1) & (kHashSize - 1);
  }
#pragma unroll
  for (int t = 0; t < kGeo; ++t)
    if (t < geo) atomicAdd(global_acc + (long long)id * geo + t, g[t]);
}

// Called by all 32 lanes of a warp, each with one (kernel id or -1, values): every maximal run
// of consecutive lanes with the same id sums its values into the run's first lane (a segmented
// suffix scan with shuffles), which returns true; the other lanes of a run return false.
// A warp's lanes are a 4x8 pixel block, row-major (tile_dy/tile_dx): a kernel covers runs of
// them along each row.
__device__ __forceinline__ bool warp_run_sum(int id, float (&g)[kGeo], int geo) {
  const unsigned full = 0xffffffffu;
  const int lane = threadIdx.x & 31;
  const int prev = __shfl_up_sync(full, id, 1);
  const bool head = lane == 0 || prev != id;
  const unsigned heads = __ballot_sync(full, head);
  if (heads == full) return true;  // every run is one lane long (warp-uniform)
  const unsigned later = lane == 31 ? 0u : heads & (full << (lane + 1));
  const int end = later ? __ffs(later) - 1 : 32;  // one past the last lane of this lane's run
#if !defined(__CUDA_ARCH__) || __CUDA_ARCH__ >= 800
  const int longest = int(__reduce_max_sync(full, unsigned(head ? end - lane : 0)));
#else
  const int longest = 32;
#endif
  for (int o = 1; o < longest; o <<= 1) {
#pragma unroll
    for (int t = 0; t < kGeo; ++t) {
      if (t < geo) {  // geo is uniform: every lane takes part in each shuffle
        const float x = __shfl_down_sync(full, g[t], o);
        if (lane + o < end) g[t] += x;
      }
    }
  }
  return head;
}

// The pixel's occupied slots from the forward's indices (a prefix: the first empty or
// out-of-range index ends it) and their (s, l, q); returns their count.
template <int CAP>
__device__ __forceinline__ int load_slots(const BackwardArgs& a, const GpuKernel* img, const Vec3<float>& d,
                                          bool inside, long long pix, int (&ids)[CAP], float (&s)[CAP],
                                          float (&l)[CAP], float (&q)[CAP]) {
  int n = 0;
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
  return n;
}

// pixel_dots where each lane takes V float4 of the rows (D = 4 V lpp): its part of the pixel's
// dL/dF row is loaded once, not once a slot, and the loads of two slots can be in flight.
template <int V>
__device__ __forceinline__ void pixel_dots_rows(const BackwardArgs& a, const float* fb, const float* gf,
                                                const int* sid, int np, int np_max, int sub, float* gdot,
                                                int stride) {
  const int lpp = a.gl.lpp;
  float4 u[V];
#pragma unroll
  for (int v = 0; v < V; ++v)
    u[v] = np > 0 ? __ldg(reinterpret_cast<const float4*>(gf) + sub + v * lpp) : make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll 2
  for (int m = 0; m < np_max; ++m) {
    float part = 0.f;
    if (m < np) {
      const float4* phi = reinterpret_cast<const float4*>(fb + (long long)sid[m * stride] * a.D) + sub;
#pragma unroll
      for (int v = 0; v < V; ++v) {
        const float4 x = __ldg(phi + v * lpp);
        part += u[v].x * x.x + u[v].y * x.y + u[v].z * x.z + u[v].w * x.w;
      }
    }
    for (int o = lpp / 2; o > 0; o >>= 1) part += __shfl_xor_sync(0xffffffffu, part, o);
    if (m < np && sub == 0) gdot[m * stride] = part;
  }
}

// <dL/dF(pixel), phi[id]> for the pixel's np slots (ids sid[m * stride]), channel-parallel over
// its group of gl.lpp lanes (sub: this lane's place in it), into gdot[m * stride]. All lanes of
// the warp call it together (each with its own pixel): they iterate to the warp's largest np for
// the shuffles.
__device__ __forceinline__ void pixel_dots(const BackwardArgs& a, const float* fb, const float* gf, const int* sid,
                                           int np, int sub, float* gdot, int stride) {
  const int np_max = warp_max(np);
  if (a.gl.vec4 && a.D == 16 * a.gl.lpp)
    return pixel_dots_rows<4>(a, fb, gf, sid, np, np_max, sub, gdot, stride);
  if (a.gl.vec4 && a.D == 8 * a.gl.lpp)
    return pixel_dots_rows<2>(a, fb, gf, sid, np, np_max, sub, gdot, stride);
  for (int m = 0; m < np_max; ++m) {
    float part = 0.f;
    if (m < np) {
      const float* phi = fb + (long long)sid[m * stride] * a.D;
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
    if (m < np && sub == 0) gdot[m * stride] = part;
  }
}

// One slot's per-kernel sums (v, then g_A) from its cotangents of (s, l, q).
__device__ __forceinline__ void slot_grad(const Vec3<float>& d, const GpuKernel& kn, float g_s, float g_l, float g_q,
                                          float (&g)[kGeo]) {
  const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
  const KernelGrad<float> kg = ray_kernel_vjp(d, rk, g_s, g_l, g_q);
  g[0] = kg.v.x, g[1] = kg.v.y, g[2] = kg.v.z;
  g[3] = kg.a.xx, g[4] = kg.a.xy, g[5] = kg.a.xz, g[6] = kg.a.yy, g[7] = kg.a.yz, g[8] = kg.a.zz;
}

// This thread's pixel of its CTA's tile (cta_tile: image b, tile row ty and column tx), whether
// it lies inside the image, its linear index and its ray.
struct TilePixel {
  int b, ty, tx;
  bool inside;
  long long pix;
  Vec3<float> d;
};

__device__ __forceinline__ TilePixel tile_pixel(const BackwardArgs& a) {
  TilePixel p;
  cta_tile(a.perm, a.tiles_x, p.b, p.ty, p.tx);
  const int row = p.ty * kTile + tile_dy(threadIdx.x), col = p.tx * kTile + tile_dx(threadIdx.x);
  p.inside = row < a.H && col < a.W;
  p.pix = ((long long)p.b * a.H + row) * a.W + col;
  const float* in = a.intr + 4 * p.b;
  p.d = pixel_ray(row, col, in[0], in[1], in[2], in[3]);
  return p;
}

// The tile kernels' shared table, emptied (all threads of the CTA).
__device__ __forceinline__ void clear_table(int* hkeys, float* hvals, int geo) {
  for (int e = threadIdx.x; e < kHashSize; e += kThreads) {
    hkeys[e] = -1;
#pragma unroll
    for (int t = 0; t < kGeo; ++t)
      if (t < geo) hvals[t * kHashSize + e] = 0.f;
  }
}

// The tile's dot products <dL/dF, phi> (pixel_dots), a group of gl.lpp lanes per pixel, all
// threads of the CTA: pixel p's slot m id at sid[p * pixel_stride + m * slot_stride] (slot counts
// sn[p]), its products to gdot at the same place. Pixels outside the image have none.
__device__ __forceinline__ void tile_dots(const BackwardArgs& a, int b, int ty, int tx, const int* sn, const int* sid,
                                          float* gdot, int pixel_stride, int slot_stride) {
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, ppw = 32 / a.gl.lpp, sub = lane % a.gl.lpp;
  const float* fb = a.feats + (a.shared_feats ? 0 : (long long)b * a.N * a.D);
  for (int p0 = warp * ppw; p0 < kThreads; p0 += kWarps * ppw) {
    const int p = p0 + lane / a.gl.lpp;
    const int prow = ty * kTile + tile_dy(p), pcol = tx * kTile + tile_dx(p);
    const int np = (prow < a.H && pcol < a.W) ? sn[p] : 0;
    const float* gf = a.g_f + (((long long)b * a.H + prow) * a.W + pcol) * a.D;
    pixel_dots(a, fb, gf, sid + p * pixel_stride, np, sub, gdot + p * pixel_stride, slot_stride);
  }
}

// Slot j of pixel pix (kernel id, -1 for none; its sums g) into the reduction: in atomic mode
// (lane runs merged first) into the tile's table, else its own contribution row.
// All lanes of the warp call it (the run merging shuffles).
__device__ __forceinline__ void reduce_slot(const BackwardArgs& a, bool atomic_mode, int* hkeys, float* hvals,
                                            float* image_acc, long long pix, int j, int id, float (&g)[kGeo]) {
  if (atomic_mode) {
    if (warp_run_sum(id, g, a.geo) && id >= 0) hash_add(hkeys, hvals, image_acc, id, g, a.geo);
  } else if (id >= 0) {
    float* c = a.contrib + (pix * a.K + j) * a.geo;
#pragma unroll
    for (int t = 0; t < kGeo; ++t)
      if (t < a.geo) c[t] = g[t];
  }
}

// Slot j's per-kernel sums from its cotangents of (s, l, q) into the reduction (reduce_slot);
// id = -1 where the pixel has no slot j (zero sums). All lanes of the warp call it.
__device__ __forceinline__ void reduce_slot_grad(const BackwardArgs& a, bool atomic_mode, int* hkeys, float* hvals,
                                                 float* image_acc, const Vec3<float>& d, const GpuKernel* img,
                                                 long long pix, int j, int id, float g_s, float g_l, float g_q) {
  float g[kGeo];
  if (id >= 0) {
    slot_grad(d, img[id], g_s, g_l, g_q, g);
  } else {
#pragma unroll
    for (int t = 0; t < kGeo; ++t) g[t] = 0.f;
  }
  reduce_slot(a, atomic_mode, hkeys, hvals, image_acc, pix, j, id, g);
}

// After the tile's last slot, in atomic mode: its table to the image's accumulator, one atomic
// per (kernel, sum). All threads of the CTA.
__device__ __forceinline__ void flush_table(bool atomic_mode, const int* hkeys, const float* hvals, float* image_acc,
                                            int geo) {
  if (!atomic_mode) return;
  __syncthreads();
  for (int e = threadIdx.x; e < kHashSize; e += kThreads) {
    const int id = hkeys[e];
    if (id < 0) continue;
    float* dst = image_acc + (long long)id * geo;
#pragma unroll
    for (int t = 0; t < kGeo; ++t)
      if (t < geo) atomicAdd(dst + t, hvals[t * kHashSize + e]);
  }
}

// The tile backward at K <= 10, each pixel's slot state in register arrays (fully unrolled).
// MIN_BLOCKS = 2 caps registers at 128 a thread so that two CTAs share an SM.
template <int CAP, int MIN_BLOCKS>
__global__ void __launch_bounds__(kThreads, MIN_BLOCKS) render_backward_tiles(BackwardArgs a) {
  extern __shared__ unsigned char smem[];
  int* hkeys = reinterpret_cast<int*>(smem);                  // [kHashSize]
  float* hvals = reinterpret_cast<float*>(hkeys + kHashSize);  // [geo, kHashSize]
  float* gdot = hvals + a.geo * kHashSize;                     // [kThreads * K]
  int* sid = reinterpret_cast<int*>(gdot + kThreads * a.K);    // [kThreads * K]
  int* sn = sid + kThreads * a.K;                              // [kThreads]
  const auto [b, ty, tx, inside, pix, d] = tile_pixel(a);
  const GpuKernel* img = a.packed + (long long)b * a.N;
  const bool atomic_mode = a.acc != nullptr;
  clear_table(hkeys, hvals, a.geo);
  int ids[CAP];
  float s[CAP], l[CAP], q[CAP];
  const int n = load_slots<CAP>(a, img, d, inside, pix, ids, s, l, q);
#pragma unroll
  for (int j = 0; j < CAP; ++j)
    if (j < a.K) sid[threadIdx.x * a.K + j] = j < n ? ids[j] : 0;
  sn[threadIdx.x] = n;
  __syncthreads();
  // <dL/dF(pixel), phi[id]> per slot, channel-parallel with a reduction over the pixel's lanes.
  if (a.g_f) tile_dots(a, b, ty, tx, sn, sid, gdot, a.K, 1);
  __syncthreads();
  // Every thread of the block takes part from here on (pixels outside the image have n = 0):
  // the run merging shuffles across the whole warp.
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
  // The compositing VJP needs the slot weights (the forward's, not recomputed) only as products
  // g_w * w: they are loaded only now and folded into g_w, with weights of one passed (constants
  // the compiler folds), so that no weight array stays live across the dot products above.
  float ones[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    g_w[j] = j < n ? g_w[j] * a.weights[pix * a.K + j] : 0.f;
    ones[j] = 1.f;
  }
  composite_vjp<float, CAP>(n, s, l, q, ones, g_w, a.absorptivity, g_s, g_l, g_q);
  float* const image_acc = atomic_mode ? a.acc + (long long)b * a.N * a.geo : nullptr;
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    if (!__any_sync(0xffffffffu, j < n)) break;  // occupied slots are a prefix: none later in this warp
    reduce_slot_grad(a, atomic_mode, hkeys, hvals, image_acc, d, img, pix, j, j < n ? ids[j] : -1, g_s[j], g_l[j],
                     g_q[j]);
  }
  flush_table(atomic_mode, hkeys, hvals, image_acc, a.geo);
}

// The tile backward at K > 10: as render_backward_tiles, with each pixel's slot state in
// shared-memory columns (slot j of thread t at [j * kThreads + t]: conflict-free) instead of
// register arrays, so that the slot loops are not unrolled and the compositing VJP runs one
// copy of its pair code (composite_vjp_columns, render_math.h). A fraction of the registers and
// of the code (the unrolled K x K VJP thrashed the instruction cache at K = 16), for
// 4 K floats a pixel of shared memory. Phases: the slot ids; the dot products <dL/dF, phi>
// (other lanes write a pixel's column); then each thread on its own column: c = g_w w, the
// slots' l, sqrt(s), e^{-q}, the VJP in place, the per-(ray, kernel) VJP and the reduction.
template <int CAP, int MIN_BLOCKS>
__global__ void __launch_bounds__(kThreads, MIN_BLOCKS) render_backward_columns(BackwardArgs a) {
  extern __shared__ unsigned char smem[];
  int* hkeys = reinterpret_cast<int*>(smem);                  // [kHashSize]
  float* hvals = reinterpret_cast<float*>(hkeys + kHashSize);  // [geo, kHashSize]
  int* sid = reinterpret_cast<int*>(hvals + a.geo * kHashSize);  // [K, kThreads] slot ids
  float* col_l = reinterpret_cast<float*>(sid + kThreads * a.K);  // dot products, then l, then g_l
  float* col_s = col_l + kThreads * a.K;                          // sqrt(s), then g_s
  float* col_q = col_s + kThreads * a.K;                          // e^{-q}, then g_q
  int* sn = reinterpret_cast<int*>(col_q + kThreads * a.K);        // [kThreads]
  const int t = threadIdx.x;
  const auto [b, ty, tx, inside, pix, d] = tile_pixel(a);
  const GpuKernel* img = a.packed + (long long)b * a.N;
  const bool atomic_mode = a.acc != nullptr;
  clear_table(hkeys, hvals, a.geo);
  // The occupied slots: a prefix of the forward's indices (the first empty or out-of-range one
  // ends it).
  int n = 0;
  if (inside) {
    for (int j = 0; j < a.K; ++j) {
      const int id = a.indices[pix * a.K + j];
      if (id < 0 || id >= a.N) break;
      sid[j * kThreads + t] = id;
      n = j + 1;
    }
  }
  sn[t] = n;
  __syncthreads();
  if (a.g_f) tile_dots(a, b, ty, tx, sn, sid, col_l, 1, kThreads);
  __syncthreads();
  // From here on a thread touches only its own column; every thread of the block takes part
  // (pixels outside the image have n = 0): the run merging shuffles across the whole warp.
  float c[CAP];  // g_w w per slot (zero beyond n)
#pragma unroll
  for (int m = 0; m < CAP; ++m) {
    float g = 0.f;
    if (m < n) {
      if (a.g_w_in) g += a.g_w_in[pix * a.K + m];
      if (a.g_f) g += col_l[m * kThreads + t];
      g *= a.weights[pix * a.K + m];
    }
    c[m] = g;
  }
  for (int j = 0; j < n; ++j) {
    const GpuKernel kn = img[sid[j * kThreads + t]];
    const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
    col_l[j * kThreads + t] = rk.l;
    col_s[j * kThreads + t] = nbf_sqrt(rk.s);
    col_q[j * kThreads + t] = nbf_exp(-rk.q);
  }
  float l[CAP];
#pragma unroll
  for (int m = 0; m < CAP; ++m) l[m] = m < n ? col_l[m * kThreads + t] : 0.f;
  const int n_max = warp_max(n);
  composite_vjp_columns<float, CAP>(n, n_max, l, c, a.absorptivity, col_l + t, col_s + t, col_q + t, kThreads);
  float* const image_acc = atomic_mode ? a.acc + (long long)b * a.N * a.geo : nullptr;
#pragma unroll 1
  for (int j = 0; j < n_max; ++j) {
    const int e = j * kThreads + t;
    const bool used = j < n;
    reduce_slot_grad(a, atomic_mode, hkeys, hvals, image_acc, d, img, pix, j, used ? sid[e] : -1,
                     used ? col_s[e] : 0.f, used ? col_l[e] : 0.f, used ? col_q[e] : 0.f);
  }
  flush_table(atomic_mode, hkeys, hvals, image_acc, a.geo);
}

// grad_means = A_sym v and grad_precisions = g_A from the sums of one kernel (either output may
// be null); every row is written. An invalid kernel is never selected: its gradient is zero (A v
// would be 0 * inf there).
__device__ __forceinline__ void write_geometry(const GpuKernel& kn, const float (&acc)[kGeo], float* g_mu, float* g_a) {
  const bool valid = kn.valid != 0.f;
  if (g_mu) {
    const Vec3<float> gm = mul(kernel_a(kn), Vec3<float>{acc[0], acc[1], acc[2]});
    g_mu[0] = valid ? gm.x : 0.f, g_mu[1] = valid ? gm.y : 0.f, g_mu[2] = valid ? gm.z : 0.f;
  }
  if (g_a) {
    const float full[9] = {acc[3], acc[4], acc[5], acc[4], acc[6], acc[7], acc[5], acc[7], acc[8]};
#pragma unroll
    for (int e = 0; e < 9; ++e) g_a[e] = valid ? full[e] : 0.f;
  }
}

__global__ void finalize_geometry(const GpuKernel* __restrict__ packed, const float* __restrict__ acc, int geo,
                                  long long rows, float* __restrict__ g_mu, float* __restrict__ g_a) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= rows) return;
  float v[kGeo];
#pragma unroll
  for (int t = 0; t < kGeo; ++t) v[t] = t < geo ? acc[i * geo + t] : 0.f;
  write_geometry(packed[i], v, g_mu ? g_mu + 3 * i : nullptr, g_a ? g_a + 9 * i : nullptr);
}

// Deterministic geometry reduction: one thread per (image, kernel) sums its slots in order.
__global__ void reduce_geometry(const int* __restrict__ values, const int* __restrict__ offsets, long long rows,
                                const float* __restrict__ contrib, int geo, const GpuKernel* __restrict__ packed,
                                float* __restrict__ g_mu, float* __restrict__ g_a) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= rows) return;
  float acc[kGeo] = {0.f};
  for (int e = offsets[i]; e < offsets[i + 1]; ++e) {
    const float* c = contrib + (long long)values[e] * geo;
#pragma unroll
    for (int t = 0; t < kGeo; ++t)
      if (t < geo) acc[t] += c[t];
  }
  write_geometry(packed[i], acc, g_mu ? g_mu + 3 * i : nullptr, g_a ? g_a + 9 * i : nullptr);
}

}  // namespace cuda_detail

using namespace cuda_detail;

namespace {

// A tensor the forward handed over (registration.cpp): usable when given; one that does not fit
// these inputs is a caller's error, not a reason to recompute silently.
bool forward_state_given(const std::optional<at::Tensor>& t, at::ScalarType type, int64_t numel,
                         const at::Tensor& means, const char* name) {
  if (!t || !t->defined()) return false;
  TORCH_CHECK_VALUE(t->scalar_type() == type && t->numel() == numel && t->is_contiguous() &&
                        t->device() == means.device(),
                    name, " must be the forward's output for these inputs (", numel, " contiguous ",
                    c10::toString(type), " on ", means.device(), "), got ", t->numel(), " ",
                    c10::toString(t->scalar_type()), " on ", t->device());
  return true;
}

// Heavy-first order of the backward's tiles: the forward's ranking when it made one (nbf_ext
// passes it only for binned renders), else one ranked here on the occupied slots per tile, for
// grids of at most kRankMax tiles; null (block order) for larger grids. `keep` holds the buffer.
const int* backward_tile_order(const BackwardArgs& a, const std::optional<at::Tensor>& tile_order, int64_t b,
                               int tiles_x, int tiles_y, const at::Tensor& means, at::Tensor& keep,
                               cudaStream_t stream) {
  const int64_t tiles = b * tiles_x * tiles_y;
  if (tiles > kRankMax) return nullptr;
  if (forward_state_given(tile_order, at::kInt, tiles, means, "tile_order") &&
      forward_ranks_tiles(b, a.N, tiles_x, tiles_y, /*binning=*/true))
    return tile_order->data_ptr<int>();
  at::Tensor work = at::empty({tiles}, means.options().dtype(at::kLong));
  keep = at::empty({tiles}, means.options().dtype(at::kInt));
  auto* work_p = reinterpret_cast<unsigned long long*>(work.data_ptr<int64_t>());
  count_tile_slots<<<dim3(tiles_x, tiles_y, int(b)), kThreads, 0, stream>>>(a.indices, a.N, a.H, a.W, a.K, work_p);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  launch_rank_tiles(work_p, int(tiles), keep.data_ptr<int>(), stream);
  return keep.data_ptr<int>();
}

// The tile kernel: slot state in registers up to K = 10, where that form is faster, in
// shared-memory columns above, where the unrolled K x K VJP outgrows the instruction cache and
// the registers (DESIGN.md). Register bounds (ptxas, sm_90): registers CAP 10 at two CTAs an SM,
// columns CAP 16 at three; the rarer CAPs unbounded.
void launch_backward_tiles(const BackwardArgs& a, int b, cudaStream_t stream) {
  const dim3 grid((a.W + kTile - 1) / kTile, (a.H + kTile - 1) / kTile, b);
  const size_t table = size_t(kHashSize) * (sizeof(int) + a.geo * sizeof(float));
  auto launch = [&](auto kernel, size_t column_floats) {
    // The table, the slot ids, `column_floats` float columns [K, kThreads] and the slot counts.
    const size_t smem = table + size_t(kThreads) * a.K * (sizeof(int) + column_floats * sizeof(float)) +
                        kThreads * sizeof(int);
    allow_smem(kernel, smem, /*max_carveout=*/column_floats > 1);
    kernel<<<grid, kThreads, smem, stream>>>(a);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  dispatch_cap(a.K, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    if constexpr (CAP == 10) {
      launch(render_backward_tiles<CAP, 2>, 1);
    } else if constexpr (CAP < 10) {
      launch(render_backward_tiles<CAP, 1>, 1);
    } else if constexpr (CAP == 16) {
      launch(render_backward_columns<CAP, 3>, 3);
    } else {
      launch(render_backward_columns<CAP, 1>, 3);
    }
  });
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> render_backward_cuda(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    const at::Tensor& indices, const at::Tensor& weights, const std::optional<at::Tensor>& grad_features_out,
    const std::optional<at::Tensor>& grad_weights, double absorptivity, bool features_grad, bool means_grad,
    bool precisions_grad, bool deterministic, const std::optional<at::Tensor>& packed,
    const std::optional<at::Tensor>& tile_order) {
  const int64_t dim = check_render_inputs(means, precisions, features, intrinsics);
  check_cuda_inputs(means);
  const int64_t b = means.size(0), n = means.size(1);
  TORCH_CHECK_VALUE(b <= kMaxImages, "the CUDA kernels take at most ", kMaxImages, " images a call, got ", b);
  check_slots(indices, b, indices.size(1), indices.size(2), means.device());
  const c10::cuda::CUDAGuard guard(means.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const std::pair<bool, bool> given = check_render_cotangents(grad_features_out, grad_weights, indices, dim, means);
  const bool has_gf = given.first, has_gw = given.second;
  const int H = int(indices.size(1)), W = int(indices.size(2)), K = int(indices.size(3));
  check_slot_weights(weights, indices, means);
  const bool geometry_grad = means_grad || precisions_grad;
  const bool want_w = features_grad && has_gf;
  auto opts = means.options();
  // Written whole by the kernels below (finalize / reduce write every row), hence empty.
  at::Tensor g_means = means_grad ? at::empty_like(means) : at::empty({0}, opts);
  at::Tensor g_prec = precisions_grad ? at::empty_like(precisions) : at::empty({0}, opts);
  at::Tensor g_feats = features_grad ? at::empty_like(features) : at::empty({0}, opts);
  if (b == 0 || n == 0 || (!has_gf && !has_gw) || (!geometry_grad && !want_w)) {
    g_means.zero_(), g_prec.zero_(), g_feats.zero_();
    return {g_means, g_prec, g_feats};
  }
  if (!want_w) g_feats.zero_();
  if (want_w) {
    const bool shared = features.dim() == 2;
    const Segments seg = kernel_major_cuda(indices, int(n), shared, true, stream);
    launch_reduce_features(seg, shared ? int(n) : int(b * n), K, weights.data_ptr<float>(),
                           grad_features_out->data_ptr<float>(), int(dim), g_feats.data_ptr<float>(), nullptr, stream);
  }
  if (!geometry_grad) return {g_means, g_prec, g_feats};
  const int tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  // The forward's packed kernels when given (registration.cpp), else packed here.
  const at::Tensor kernels =
      forward_state_given(packed, at::kFloat, b * n * kPackedFloats, means, "packed")
          ? *packed
          : pack_cuda(means, precisions, intrinsics, H, W, tiles_x, tiles_y, 1.f, false, false, false, nullptr, stream)
                .kernels;
  const int geo = precisions_grad ? kGeo : 3;
  at::Tensor acc = deterministic ? at::Tensor() : at::zeros({b * n, geo}, opts);
  // Zeroed: slots after a gap in caller-given indices are never written but still reduced.
  at::Tensor contrib = deterministic ? at::zeros({b * H * W * K, geo}, opts) : at::Tensor();
  BackwardArgs args;
  args.packed = reinterpret_cast<const GpuKernel*>(kernels.data_ptr<float>());
  args.intr = intrinsics.data_ptr<float>();
  args.feats = features.data_ptr<float>();
  args.shared_feats = features.dim() == 2;
  args.indices = indices.data_ptr<int>();
  args.weights = weights.data_ptr<float>();
  args.g_f = has_gf ? grad_features_out->data_ptr<float>() : nullptr;
  args.g_w_in = has_gw ? grad_weights->data_ptr<float>() : nullptr;
  args.N = int(n), args.H = H, args.W = W, args.D = int(dim), args.K = K, args.tiles_x = tiles_x;
  args.absorptivity = float(absorptivity);
  args.geo = geo;
  args.gl = gather_layout(dim, {features.data_ptr(), has_gf ? grad_features_out->data_ptr() : nullptr});
  args.acc = deterministic ? nullptr : acc.data_ptr<float>();
  args.contrib = deterministic ? contrib.data_ptr<float>() : nullptr;
  at::Tensor own_order;
  args.perm = backward_tile_order(args, tile_order, b, tiles_x, tiles_y, means, own_order, stream);
  launch_backward_tiles(args, int(b), stream);
  const int threads = 256, blocks = int((b * n + threads - 1) / threads);
  float* g_mu_p = means_grad ? g_means.data_ptr<float>() : nullptr;
  float* g_a_p = precisions_grad ? g_prec.data_ptr<float>() : nullptr;
  if (!deterministic) {
    finalize_geometry<<<blocks, threads, 0, stream>>>(args.packed, acc.data_ptr<float>(), geo, b * n, g_mu_p, g_a_p);
  } else {
    const Segments seg = kernel_major_cuda(indices, int(n), false, true, stream);
    reduce_geometry<<<blocks, threads, 0, stream>>>(seg.values.data_ptr<int>(), seg.offsets.data_ptr<int>(), b * n,
                                                    contrib.data_ptr<float>(), geo, args.packed, g_mu_p, g_a_p);
  }
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return {g_means, g_prec, g_feats};
}
}  // namespace nbf

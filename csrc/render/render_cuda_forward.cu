// CUDA backend of the renderer (docs/renderer.md), float32. The per-(ray, kernel) maths and the
// compositing come from render_math.h, shared with the CPU backend.
//
// Forward, one stream, no host synchronization (so a fitting step can be captured in a graph):
//   1. prepare_kernels   one thread per (image, kernel): pack mu / A_sym / validity, the
//                        dual-conic screen rectangle (pixels), per-tile counts (atomics).
//   2. cub scan          per-tile offsets into one fixed-capacity list buffer.
//   3. fill_tile_lists   kernel ids into their tiles' segments (order is irrelevant: the slot
//                        selection is by (depth, index), a total order).
//   4. render_tiles      one CTA per (image, tile), one thread per pixel: the tile's kernels
//                        stream through shared memory in chunks with their rectangles; a warp
//                        (a 4x8 pixel block) skips those whose rectangle misses it, a pixel
//                        those whose rectangle misses the pixel; each pixel keeps its K nearest
//                        candidates in registers, composites (K x K erf) and stages its slots in
//                        shared memory; then warps gather features channel-parallel (float4).
//   With tile lists (large scenes) a tile first sorts its kernels by a depth lower bound in
//   shared memory and streams them nearest first: a pixel stops once the bound passes its K-th
//   slot, a warp and the tile once all their pixels have (NBF_CUDA_DEPTH_ORDER=0|1 forces it).
//   Grids of at most kRankMax tiles (e.g. the 3DNBF body, 32 images at 80x80) run their tiles
//   busiest first (rank_tiles on the per-tile kernel counts), so that the light tiles fill the
//   tail instead of a busy one starting last (NBF_CUDA_HEAVY_FIRST=0 off).
//   If the lists overflow their capacity (detected on the device), every tile falls back to
//   scanning all kernels of its image against their rectangles: slower, never truncated.
//   Small scenes (N x tiles per image up to kDirectScanMax, e.g. the 3DNBF body at 80x80) skip
//   steps 2-3 and take that scan directly: each tile CTA tests all rectangles of its image
//   itself, which costs less than the extra launches and memsets of the lists.
// Backward:
//   render_backward_tiles (K <= 10; slot state in registers) or render_backward_columns (K > 10;
//   in shared-memory columns) recomputes each pixel's slots from the saved indices, the dot
//   products <dL/dF, phi> channel-parallel, the compositing VJP and the per-(ray, kernel) VJP; the 9
//   per-kernel sums (render_math.h) are reduced in a shared-memory hash table per tile and
//   flushed with one global atomic per (tile, kernel, component). Deterministic mode instead
//   writes one contribution per slot and reduces them in slot order through a kernel-major sort.
//   Feature gradients and splat use that kernel-major sort as well (warp per kernel).
// This file: steps 1-4. render_cuda_backward.cu: the backward. render_cuda_sort.cu: the sort,
// the per-kernel reductions, splat and the CUDA op registration.
#include <cub/cub.cuh>

#include <string>

#include "cuda_common.cuh"

namespace nbf {
namespace cuda_detail {
// ------------------------------------------------------------------------------ forward kernels

__global__ void prepare_kernels(const float* __restrict__ means, const float* __restrict__ prec,
                                const float* __restrict__ intr, int B, int N, int H, int W, int tiles_x, int tiles_y,
                                float cutoff, bool binning, bool depth_bounds, GpuKernel* __restrict__ packed,
                                int4* __restrict__ rects, unsigned long long* __restrict__ tile_counts) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= (long long)B * N) return;
  const int b = int(i / N);
  const Vec3<float> mu = {means[3 * i], means[3 * i + 1], means[3 * i + 2]};
  const Sym3<float> a = symmetric_part(prec + 9 * i);
  const bool valid = kernel_valid(mu, a);
  const Vec3<double> mu_d = {double(mu.x), double(mu.y), double(mu.z)};
  const Sym3<double> a_d = {double(a.xx), double(a.xy), double(a.xz), double(a.yy), double(a.yz), double(a.zz)};
  // The depth bound only where the tiles traverse in depth order (double precision: it costs).
  const float zmin = depth_bounds && valid ? __double2float_rd(depth_lower_bound(mu_d, a_d, double(cutoff))) : 0.f;
  packed[i] = {mu.x, mu.y, mu.z, valid ? 1.f : 0.f, a.xx, a.xy, a.xz, a.yy, a.yz, a.zz, zmin, 0.f};
  if (!rects) return;
  int4 r = make_int4(0, 0, -1, -1);
  if (valid) {
    if (!binning) {
      r = make_int4(0, 0, W - 1, H - 1);
    } else {
      const float* in = intr + 4 * b;
      const PixelRect px = kernel_pixel_rect(mu_d, a_d, double(cutoff), in[0], in[1], in[2], in[3], H, W);
      if (px.x0 <= px.x1 && px.y0 <= px.y1) r = make_int4(px.x0, px.y0, px.x1, px.y1);
    }
  }
  rects[i] = r;
  if (tile_counts) {
    const long long base = (long long)b * tiles_x * tiles_y;
    for (int ty = tile_of(r.y); ty <= tile_of(r.w); ++ty)
      for (int tx = tile_of(r.x); tx <= tile_of(r.z); ++tx) atomicAdd(tile_counts + base + ty * tiles_x + tx, 1ull);
  }
}

__global__ void fill_tile_lists(const int4* __restrict__ rects, int B, int N, int tiles_x, int tiles_y,
                                const unsigned long long* __restrict__ offsets, unsigned long long* __restrict__ cursor,
                                int* __restrict__ lists, long long capacity) {
  const long long i = blockIdx.x * (long long)blockDim.x + threadIdx.x;
  if (i >= (long long)B * N) return;
  const int4 r = rects[i];
  const long long base = (i / N) * (long long)tiles_x * tiles_y;
  for (int ty = tile_of(r.y); ty <= tile_of(r.w); ++ty)
    for (int tx = tile_of(r.x); tx <= tile_of(r.z); ++tx) {
      const long long t = base + ty * tiles_x + tx;
      const unsigned long long pos = offsets[t] + atomicAdd(cursor + t, 1ull);
      if (pos < (unsigned long long)capacity) lists[pos] = int(i % N);
    }
}

// One warp per tile (8 a CTA): each CTA loads all counts, and a tile's rank (the tiles with a
// larger count, or an equal count and a smaller index) is summed over its warp's lanes. (A
// thread per tile walking all counts took 11.8 us for 800 tiles on an H100, latency-bound.)
constexpr int kRankWarps = 8;
__global__ void rank_tiles(const unsigned long long* __restrict__ counts, int tiles, int* __restrict__ perm) {
  __shared__ unsigned c[kRankMax];
  for (int t = threadIdx.x; t < tiles; t += blockDim.x) c[t] = unsigned(min(counts[t], 0xffffffffull));
  __syncthreads();
  const int t = blockIdx.x * kRankWarps + threadIdx.x / 32, lane = threadIdx.x & 31;
  if (t >= tiles) return;  // the whole warp
  const unsigned mine = c[t];
  int rank = 0;
#pragma unroll 4
  for (int u = lane; u < tiles; u += 32) rank += (c[u] > mine) | (c[u] == mine && u < t);
  for (int o = 16; o > 0; o >>= 1) rank += __shfl_xor_sync(0xffffffffu, rank, o);
  if (lane == 0) perm[rank] = t;
}

struct TileLists {
  const unsigned long long* offsets;  // [B * T] exclusive scan of counts
  const unsigned long long* counts;   // [B * T]
  const int* lists;
  long long capacity;
  bool enabled;
};

// Up to this many kernels of a tile are sorted by depth bound in shared memory (16 KB); a tile
// with more streams them unsorted (no early termination, same result).
constexpr int kSortMax = 2048;

// Ascending order of (depth bound, id) as one 64-bit key: the float's bits mapped to an
// unsigned order (negative values flipped), the id below.
__device__ __forceinline__ unsigned long long depth_key(float z, int id) {
  const unsigned u = __float_as_uint(z);
  const unsigned o = (u & 0x80000000u) ? ~u : (u | 0x80000000u);
  return (static_cast<unsigned long long>(o) << 32) | static_cast<unsigned>(id);
}

__device__ __forceinline__ float key_depth(unsigned long long key) {
  const unsigned o = unsigned(key >> 32);
  return __uint_as_float((o & 0x80000000u) ? (o & 0x7fffffffu) : ~o);
}

// Bitonic sort of keys[0, n2) in shared memory, n2 a power of two; all threads of the CTA call it.
__device__ __forceinline__ void block_bitonic_sort(unsigned long long* keys, int n2) {
  for (int k = 2; k <= n2; k <<= 1) {
    for (int j = k >> 1; j > 0; j >>= 1) {
      for (int t = threadIdx.x; t < n2 / 2; t += kThreads) {
        const int i = ((t & ~(j - 1)) << 1) | (t & (j - 1)), p = i + j;
        const unsigned long long x = keys[i], y = keys[p];
        if ((x > y) == ((i & k) == 0)) keys[i] = y, keys[p] = x;
      }
      __syncthreads();
    }
  }
}

// The key of slot j of the CAP-long register list, without dynamic indexing (which would put
// the list in local memory).
template <int CAP>
__device__ __forceinline__ float key_at(const float (&keys)[CAP], int j) {
  float v = INFINITY;
#pragma unroll
  for (int i = 0; i < CAP; ++i)
    if (i == j) v = keys[i];
  return v;
}

// Candidates chunk[0, m) against this pixel (all threads of a warp call it). ordered: the chunk
// is in ascending depth bound; `kth` is the K-th nearest key so far, and a pixel is `done` once
// a bound exceeds it (no later kernel can enter its first K slots).
template <int CAP>
__device__ __forceinline__ void scan_chunk(const GpuKernel* chunk, const int4* chunk_rects, const int* chunk_ids, int m,
                                           bool ordered, bool cull, int wx0, int wx1, int wy0, int wy1, int row,
                                           int col, const Vec3<float>& d, int K, float cutoff, float near, bool& done,
                                           float& kth, float (&keys)[CAP], int (&ids)[CAP]) {
  for (int j = 0; j < m; ++j) {
    const int4 r = chunk_rects[j];
    if (cull && (r.x > wx1 || r.z < wx0 || r.y > wy1 || r.w < wy0)) continue;  // misses the warp's block (uniform)
    if (ordered) {
      if (chunk[j].zmin > kth) done = true;  // every later kernel's l is at least this bound
      if (__all_sync(0xffffffffu, done)) break;
    }
    if (done || (cull && (col < r.x || col > r.z || row < r.y || row > r.w))) continue;  // misses this pixel
    const GpuKernel kn = chunk[j];
    const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
    const int id = chunk_ids[j];
    if (is_candidate(rk, cutoff, near) && slot_less(rk.l, id, keys[CAP - 1], ids[CAP - 1])) {
      insert_slot(keys, ids, rk.l, id);
      if (ordered) kth = key_at(keys, K - 1);
    }
  }
}

// Keep, per pixel, the nearest candidates among the tile's kernels (streamed through shared
// memory in chunks of kThreads); returns the number of occupied slots among the first K.
// With depth_order, the tile's kernels are first sorted by their depth bound (zmin): a pixel
// whose K-th nearest candidate so far is nearer than the next bound is done, a warp whose
// pixels are all done stops, and the tile stops when all its warps are. The selection is by
// (l, id), a total order, so the traversal order changes nothing but the work.
template <int CAP>
__device__ int select_tile(const GpuKernel* __restrict__ packed, const int4* __restrict__ rects, const TileLists& tl,
                           int b, int N, int T, int tile, int tx, int ty, int row, int col, bool inside,
                           const Vec3<float>& d, int K, float cutoff, float near, bool cull, bool depth_order,
                           unsigned long long* order, float (&keys)[CAP], int (&ids)[CAP]) {
  __shared__ GpuKernel chunk[kThreads];
  __shared__ int4 chunk_rects[kThreads];
  __shared__ int chunk_ids[kThreads];
  __shared__ int chunk_n;
  // This warp's 4x8 pixel block and this tile, in pixels.
  const int wy0 = ty * kTile + tile_dy(threadIdx.x & ~31), wx0 = tx * kTile + tile_dx(threadIdx.x & ~31);
  const int wy1 = wy0 + kWarpRows - 1, wx1 = wx0 + kWarpCols - 1;
  const int ty0 = ty * kTile, tx0 = tx * kTile;
  const int lane = threadIdx.x & 31;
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
  // The tile's kernels c0 + threadIdx.x: id, rectangle and whether it meets the tile; then a
  // warp-aggregated compaction slot (one shared atomic per warp; all threads must call it).
  auto fetch = [&](long long c, int& id, int4& r) {
    id = -1;
    r = make_int4(0, 0, -1, -1);
    if (c >= count) return false;
    id = use_lists ? tl.lists[begin + c] : int(c);
    r = rects[(long long)b * N + id];
    // Without lists, keep the kernels whose rectangle meets this tile.
    return use_lists || (r.x < tx0 + kTile && r.z >= tx0 && r.y < ty0 + kTile && r.w >= ty0);
  };
  auto compact = [&](bool take) {
    const unsigned taken = __ballot_sync(0xffffffffu, take);
    int base = 0;
    if (lane == 0 && taken) base = atomicAdd(&chunk_n, __popc(taken));
    base = __shfl_sync(0xffffffffu, base, 0);
    return base + __popc(taken & ((1u << lane) - 1u));
  };
  bool done = !inside;  // with depth_order: no later kernel can enter this pixel's first K slots
  float kth = INFINITY;  // the K-th nearest key so far
  bool ordered = false;
  if (depth_order && (!use_lists || count <= kSortMax)) {
    // Gather the tile's (depth bound, id) keys; more than kSortMax of them: unordered below.
    if (threadIdx.x == 0) chunk_n = 0;
    __syncthreads();
    for (long long c0 = 0; c0 < count; c0 += kThreads) {
      int id;
      int4 r;
      const bool take = fetch(c0 + threadIdx.x, id, r);
      const int slot = compact(take);
      if (take && slot < kSortMax) order[slot] = depth_key(img[id].zmin, id);
      if (!use_lists) {  // scan path: stop gathering once past kSortMax (then unordered below)
        __syncthreads();
        const bool over = chunk_n > kSortMax;
        if (__syncthreads_or(over)) break;
      }
    }
    __syncthreads();
    const int m = chunk_n;  // uniform
    __syncthreads();
    if (m <= kSortMax) {
      ordered = true;
      int n2 = 1;
      while (n2 < m) n2 <<= 1;
      for (int i = m + threadIdx.x; i < n2; i += kThreads) order[i] = ~0ull;
      __syncthreads();
      block_bitonic_sort(order, n2);
      for (int c0 = 0; c0 < m; c0 += kThreads) {
        const int c = c0 + threadIdx.x;
        if (c < m) {
          const int id = int(unsigned(order[c] & 0xffffffffu));
          chunk[threadIdx.x] = img[id];
          chunk_rects[threadIdx.x] = rects[(long long)b * N + id];
          chunk_ids[threadIdx.x] = id;
        }
        __syncthreads();
        scan_chunk<CAP>(chunk, chunk_rects, chunk_ids, min(kThreads, m - c0), true, cull, wx0, wx1, wy0, wy1, row,
                        col, d, K, cutoff, near, done, kth, keys, ids);
        // Pixels that no kernel of this chunk reached are done too if the next bound is past them.
        if (c0 + kThreads < m && key_depth(order[c0 + kThreads]) > kth) done = true;
        if (__syncthreads_and(done)) break;
      }
    }
  }
  if (!ordered) {
    for (long long c0 = 0; c0 < count; c0 += kThreads) {
      if (threadIdx.x == 0) chunk_n = 0;
      __syncthreads();
      int id;
      int4 r;
      const bool take = fetch(c0 + threadIdx.x, id, r);
      const int slot = compact(take);
      if (take) {
        chunk[slot] = img[id];
        chunk_rects[slot] = r;
        chunk_ids[slot] = id;
      }
      __syncthreads();
      scan_chunk<CAP>(chunk, chunk_rects, chunk_ids, chunk_n, false, cull, wx0, wx1, wy0, wy1, row, col, d, K,
                      cutoff, near, done, kth, keys, ids);
      __syncthreads();
    }
  }
  int n = 0;
#pragma unroll
  for (int j = 0; j < CAP; ++j)
    if (j < K && ids[j] != INT_MAX) n = j + 1;
  return n;
}

// gather_pixel_features where each lane of the pixel's group takes V float4 of the row (D = 4 V
// lpp): the V loads of a slot are independent, so more of them are in flight per lane.
template <int V>
__device__ __forceinline__ void gather_rows(const float* __restrict__ feats, int D, int np, const float* sw,
                                            const int* sid, int stride, float* __restrict__ dst, int sub, int lpp) {
  float4 acc[V];
#pragma unroll
  for (int v = 0; v < V; ++v) acc[v] = make_float4(0.f, 0.f, 0.f, 0.f);
#pragma unroll 4
  for (int m = 0; m < np; ++m) {
    const float wt = sw[m * stride];
    const float4* row = reinterpret_cast<const float4*>(feats + (long long)sid[m * stride] * D) + sub;
#pragma unroll
    for (int v = 0; v < V; ++v) {
      const float4 x = __ldg(row + v * lpp);
      acc[v].x += wt * x.x, acc[v].y += wt * x.y, acc[v].z += wt * x.z, acc[v].w += wt * x.w;
    }
  }
  float4* out = reinterpret_cast<float4*>(dst) + sub;
#pragma unroll
  for (int v = 0; v < V; ++v) out[v * lpp] = acc[v];
}

// The pixel's feature row from its np slots (weights sw[m * stride], ids sid[m * stride]).
__device__ __forceinline__ void gather_pixel_features(const float* __restrict__ feats, int D, int np,
                                                      const float* sw, const int* sid, int stride,
                                                      float* __restrict__ dst, int sub, const GatherLayout& g) {
  if (g.vec4 && D == 16 * g.lpp) {
    gather_rows<4>(feats, D, np, sw, sid, stride, dst, sub, g.lpp);
  } else if (g.vec4 && D == 8 * g.lpp) {
    gather_rows<2>(feats, D, np, sw, sid, stride, dst, sub, g.lpp);
  } else if (g.vec4) {
    for (int c = 4 * sub; c < D; c += 4 * g.lpp) {
      float4 acc = make_float4(0.f, 0.f, 0.f, 0.f);
      for (int m = 0; m < np; ++m) {
        const float wt = sw[m * stride];
        const float4 v = __ldg(reinterpret_cast<const float4*>(feats + (long long)sid[m * stride] * D + c));
        acc.x += wt * v.x, acc.y += wt * v.y, acc.z += wt * v.z, acc.w += wt * v.w;
      }
      *reinterpret_cast<float4*>(dst + c) = acc;
    }
  } else {
    for (int c = sub; c < D; c += g.lpp) {
      float acc = 0.f;
      for (int m = 0; m < np; ++m) acc += sw[m * stride] * __ldg(feats + (long long)sid[m * stride] * D + c);
      dst[c] = acc;
    }
  }
}

// The K slots of pixel pix (n occupied: weights w, ids) to the outputs (empty ones 0 / -1) and
// staged for the feature gather (slot j at sw[j * stride], sid[j * stride]).
template <int CAP>
__device__ __forceinline__ void write_slots(int n, int K, long long pix, const int (&ids)[CAP], const float (&w)[CAP],
                                            float* __restrict__ out_w, int* __restrict__ out_i, float* sw, int* sid,
                                            int stride) {
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    if (j < K) {
      if (out_w) {  // null: the tile writes the outputs from the staged columns (write_staged_slots)
        out_w[pix * K + j] = j < n ? w[j] : 0.f;
        out_i[pix * K + j] = j < n ? ids[j] : -1;
      }
      sw[j * stride] = j < n ? w[j] : 0.f;
      sid[j * stride] = j < n ? ids[j] : 0;
    }
  }
}

// A pixel's n selected slots (ids): their compositing weights, written with the ids to the
// outputs (K slots, empty ones 0 / -1) and staged for the feature gather (slot j at sw[j * stride],
// sid[j * stride]).
template <int CAP>
__device__ __forceinline__ void composite_and_write(const GpuKernel* img, const Vec3<float>& d, int n, int K,
                                                    float absorptivity, bool inside, long long pix,
                                                    const int (&ids)[CAP], float* __restrict__ out_w,
                                                    int* __restrict__ out_i, float* sw, int* sid, int stride) {
  float s[CAP], l[CAP], q[CAP], w[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    if (j < n) {
      const GpuKernel kn = img[ids[j]];
      const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
      s[j] = rk.s, l[j] = rk.l, q[j] = rk.q;
    } else {
      s[j] = 1.f, l[j] = 0.f, q[j] = 0.f;
    }
  }
#if NBF_CUDA_ROLLED
  composite_rolled<float, CAP>(n, s, l, q, absorptivity, w);
#else
  composite<float, CAP>(n, s, l, q, absorptivity, w);
#endif
  if (inside) write_slots<CAP>(n, K, pix, ids, w, out_w, out_i, sw, sid, stride);
}

// As composite_and_write, with the slots' l, sqrt(s), e^{-q} in shared-memory columns (slot j
// of thread t at [j * kThreads + t]) so that the compositing runs one copy of its pair code
// (composite_columns, render_math.h) with only the m-side in registers; all threads of the
// warp call it. col_w / col_id are this thread's columns of the staged weights and ids (they
// hold l and sqrt(s) during the compositing), col_p its column of e^{-q}.
template <int CAP>
__device__ __forceinline__ void composite_and_write_columns(const GpuKernel* img, const Vec3<float>& d, int n, int K,
                                                            float absorptivity, bool inside, long long pix,
                                                            const int (&ids)[CAP], float* __restrict__ out_w,
                                                            int* __restrict__ out_i, float* col_w, int* col_id,
                                                            float* col_p) {
  float* col_r = reinterpret_cast<float*>(col_id);
  float l[CAP], w[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    if (j < n) {
      const GpuKernel kn = img[ids[j]];
      const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
      l[j] = rk.l;
      col_w[j * kThreads] = rk.l;
      col_r[j * kThreads] = nbf_sqrt(rk.s);
      col_p[j * kThreads] = nbf_exp(-rk.q);
    } else {
      l[j] = 0.f;
    }
  }
  composite_columns<float, CAP>(n, warp_max(n), l, absorptivity, col_w, col_r, col_p, kThreads, w);
  if (inside) write_slots<CAP>(n, K, pix, ids, w, out_w, out_i, col_w, col_id, kThreads);
}

// The tile's slot outputs (weights, ids; empty slots 0 / -1) from the staged columns (slot j of
// pixel thread t at sw / sid[j * kThreads + t]; slot counts sn[t]), tile row by tile row: the
// K slots of a row's pixels are contiguous in the outputs, so the stores coalesce (each thread
// writing its own K slots strides them by K floats). Off with NBF_CUDA_FWD_STAGE_SLOTS=0.
__device__ __forceinline__ void write_staged_slots(const int* sn, const float* sw, const int* sid, int b, int ty,
                                                   int tx, int H, int W, int K, float* __restrict__ out_w,
                                                   int* __restrict__ out_i) {
  const int rows = min(kTile, H - ty * kTile), cols = min(kTile, W - tx * kTile);
  const int per_row = cols * K;
  for (int e = threadIdx.x; e < rows * per_row; e += kThreads) {
    const int r = e / per_row, rem = e - r * per_row, c = rem / K, j = rem - c * K;
    const int t = ((r >> 2) << 6) | ((c >> 3) << 5) | ((r & 3) << 3) | (c & 7);  // tile_dy / tile_dx inverted
    const long long o = (((long long)b * H + ty * kTile + r) * W + tx * kTile + c) * K + j;
    const bool used = j < sn[t];
    out_w[o] = used ? sw[j * kThreads + t] : 0.f;
    out_i[o] = used ? sid[j * kThreads + t] : -1;
  }
}

// MIN_BLOCKS: CTAs an SM must fit by registers (nvcc 13 without the bound capped CAP = 10 at 64
// registers and spilled); see the launch for the choice. Dynamic shared memory: the pixels'
// slot counts, then a region that holds the depth sort's keys (select_tile, when depth_order)
// and afterwards the pixels' slot columns ([K, kThreads] each: weights, ids, e^{-q}).
template <int CAP, int MIN_BLOCKS>
__global__ void __launch_bounds__(kThreads, MIN_BLOCKS) render_tiles(
    const GpuKernel* __restrict__ packed, const int4* __restrict__ rects, TileLists tl, const float* __restrict__ intr,
    const float* __restrict__ feats, bool shared_feats, int N, int H, int W, int D, int K, int tiles_x, float cutoff,
    float near, float absorptivity, bool cull, bool depth_order, bool stage_slots, GatherLayout gl,
    float* __restrict__ out_f, float* __restrict__ out_w, int* __restrict__ out_i, const int* __restrict__ perm) {
  extern __shared__ __align__(16) unsigned char smem[];
  int* sn = reinterpret_cast<int*>(smem);                // [kThreads]
  float* sw = reinterpret_cast<float*>(sn + kThreads);   // [K, kThreads] (columns)
  int* sid = reinterpret_cast<int*>(sw + kThreads * K);  // [K, kThreads]
  float* sp = reinterpret_cast<float*>(sid + kThreads * K);  // [K, kThreads] e^{-q} while compositing
  unsigned long long* order = reinterpret_cast<unsigned long long*>(sn + kThreads);  // [kSortMax], before sw
  int b, ty, tx;
  cta_tile(perm, tiles_x, b, ty, tx);
  const int T = tiles_x * gridDim.y;
  const int row = ty * kTile + tile_dy(threadIdx.x), col = tx * kTile + tile_dx(threadIdx.x);
  const bool inside = row < H && col < W;
  const float* in = intr + 4 * b;
  const Vec3<float> d = pixel_ray(row, col, in[0], in[1], in[2], in[3]);
  float keys[CAP];
  int ids[CAP];
  const int n = select_tile<CAP>(packed, rects, tl, b, N, T, ty * tiles_x + tx, tx, ty, row, col, inside, d, K,
                                 cutoff, near, cull, depth_order, order, keys, ids);
  __syncthreads();  // the sort keys share memory with sw / sid
  const long long pix = ((long long)b * H + row) * W + col;
  float* const own_w = stage_slots ? nullptr : out_w;  // null: written from the columns below
#if NBF_CUDA_SLOT_REGS
  (void)sp;
  composite_and_write<CAP>(packed + (long long)b * N, d, n, K, absorptivity, inside, pix, ids, own_w, out_i,
                           sw + threadIdx.x, sid + threadIdx.x, kThreads);
#else
  composite_and_write_columns<CAP>(packed + (long long)b * N, d, n, K, absorptivity, inside, pix, ids, own_w, out_i,
                                   sw + threadIdx.x, sid + threadIdx.x, sp + threadIdx.x);
#endif
  sn[threadIdx.x] = inside ? n : -1;
  __syncthreads();
  if (stage_slots) write_staged_slots(sn, sw, sid, b, ty, tx, H, W, K, out_w, out_i);
  // Channel-parallel feature gather: coalesced reads of feature rows and writes of pixels.
  const int lane = threadIdx.x % 32, warp = threadIdx.x / 32, ppw = 32 / gl.lpp;
  const float* fb = feats + (shared_feats ? 0 : (long long)b * N * D);
  for (int p = warp * ppw + lane / gl.lpp; p < kThreads; p += kWarps * ppw) {
    const int np = sn[p];
    if (np < 0) continue;
    const int prow = ty * kTile + tile_dy(p), pcol = tx * kTile + tile_dx(p);
    float* dst = out_f + (((long long)b * H + prow) * W + pcol) * D;
    gather_pixel_features(fb, D, np, sw + p, sid + p, kThreads, dst, lane % gl.lpp, gl);
  }
}

// Warp-granular forward for the scan path (NBF_CUDA_FWD_WARPS=1, for comparison): each warp
// renders one 4x8 pixel block on its own, without CTA barriers, so that blocks of unequal work
// even out at warp rather than tile granularity. A warp reads its image's rectangles 32 at a
// time, keeps (ballot) those meeting its block, and walks them in index order: each lane tests
// its pixel against the rectangle (shuffled from the lane that read it) and evaluates the
// kernel (one broadcast load). Same selection, compositing and gather as render_tiles.
template <int CAP>
__global__ void __launch_bounds__(kUnitWarps * 32) render_warps(
    const GpuKernel* __restrict__ packed, const int4* __restrict__ rects, const float* __restrict__ intr,
    const float* __restrict__ feats, bool shared_feats, int N, int H, int W, int D, int K, int blocks_x,
    int blocks_per_image, long long units, float cutoff, float near, float absorptivity, GatherLayout gl,
    float* __restrict__ out_f, float* __restrict__ out_w, int* __restrict__ out_i) {
  extern __shared__ __align__(16) unsigned char smem[];
  const unsigned full = 0xffffffffu;
  const int lane = threadIdx.x & 31, wib = threadIdx.x >> 5;
  const long long unit = (long long)blockIdx.x * kUnitWarps + wib;
  if (unit >= units) return;  // the whole warp
  // This warp's staging: slot counts [32], weights [32 * K], ids [32 * K].
  int* sn = reinterpret_cast<int*>(smem) + wib * 32 * (1 + 2 * K);
  float* sw = reinterpret_cast<float*>(sn + 32);
  int* sid = sn + 32 + 32 * K;
  const int b = int(unit / blocks_per_image), r = int(unit % blocks_per_image);
  const int wy0 = (r / blocks_x) * kWarpRows, wx0 = (r % blocks_x) * kWarpCols;
  const int wy1 = wy0 + kWarpRows - 1, wx1 = wx0 + kWarpCols - 1;
  const int row = wy0 + lane / kWarpCols, col = wx0 + lane % kWarpCols;
  const bool inside = row < H && col < W;
  const float* in = intr + 4 * b;
  const Vec3<float> d = pixel_ray(row, col, in[0], in[1], in[2], in[3]);
  float keys[CAP];
  int ids[CAP];
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    keys[j] = INFINITY;
    ids[j] = INT_MAX;
  }
  const GpuKernel* img = packed + (long long)b * N;
  const int4* img_rects = rects + (long long)b * N;
  for (int c0 = 0; c0 < N; c0 += 32) {
    const int c = c0 + lane;
    int4 rr = make_int4(0, 0, -1, -1);
    if (c < N) rr = img_rects[c];
    unsigned hits = __ballot_sync(full, rr.x <= wx1 && rr.z >= wx0 && rr.y <= wy1 && rr.w >= wy0);
    while (hits) {  // warp-uniform
      const int src = __ffs(hits) - 1;
      hits &= hits - 1;
      const int x0 = __shfl_sync(full, rr.x, src), y0 = __shfl_sync(full, rr.y, src);
      const int x1 = __shfl_sync(full, rr.z, src), y1 = __shfl_sync(full, rr.w, src);
      if (!inside || col < x0 || col > x1 || row < y0 || row > y1) continue;
      const int id = c0 + src;
      const GpuKernel kn = img[id];
      const RayKernel<float> rk = eval_ray_kernel(d, kernel_mu(kn), kernel_a(kn));
      if (is_candidate(rk, cutoff, near) && slot_less(rk.l, id, keys[CAP - 1], ids[CAP - 1]))
        insert_slot(keys, ids, rk.l, id);
    }
  }
  int n = 0;
#pragma unroll
  for (int j = 0; j < CAP; ++j)
    if (j < K && ids[j] != INT_MAX) n = j + 1;
  const long long pix = ((long long)b * H + row) * W + col;
  composite_and_write<CAP>(img, d, n, K, absorptivity, inside, pix, ids, out_w, out_i, sw + lane * K, sid + lane * K,
                           1);
  sn[lane] = inside ? n : -1;
  __syncwarp();
  const int ppw = 32 / gl.lpp;
  const float* fb = feats + (shared_feats ? 0 : (long long)b * N * D);
  for (int p = lane / gl.lpp; p < 32; p += ppw) {
    const int np = sn[p];
    if (np < 0) continue;
    float* dst = out_f + (((long long)b * H + wy0 + p / kWarpCols) * W + wx0 + p % kWarpCols) * D;
    gather_pixel_features(fb, D, np, sw + p * K, sid + p * K, 1, dst, lane % gl.lpp, gl);
  }
}

// Rectangle tests per image (N x tiles) up to which tiles scan all kernels instead of lists.
constexpr long long kDirectScanMax = 1ll << 17;

// NBF_CUDA_BINNING=lists|scan forces one way (tests compare them); unset or auto: by size.
bool use_tile_lists(long long n, long long tiles_per_image) {
  if (const char* env = std::getenv("NBF_CUDA_BINNING")) {
    if (std::string(env) == "lists") return true;
    if (std::string(env) == "scan") return false;
  }
  return n * tiles_per_image > kDirectScanMax;
}

long long list_capacity(long long b, long long n, long long tiles) {
  if (const char* env = std::getenv("NBF_CUDA_LIST_CAPACITY")) return std::max(1ll, std::atoll(env));
  return std::min<long long>(std::max<long long>(1ll << 20, 8 * b * n + 2 * b * tiles), 1ll << 28);
}

// Lanes per pixel of the forward's feature gather (at most; fewer where D is small):
// NBF_CUDA_FWD_LPP=1..32 (a power of two), default 8: four pixels a warp, four float4 a lane at
// D = 128 (gather_rows). W-fit D = 128 forward 0.174 ms graph against 0.193 at 32 lanes and
// 0.177 at 16 (H100, 4feb893).
int forward_max_lanes() {
  const char* env = std::getenv("NBF_CUDA_FWD_LPP");
  const int v = env ? std::atoi(env) : 8;
  return (v >= 1 && v <= 32 && (v & (v - 1)) == 0) ? v : 8;
}

bool forward_warp_units(bool lists_on) {
  const char* env = std::getenv("NBF_CUDA_FWD_WARPS");
  return !lists_on && env && env[0] == '1';
}

bool forward_ranks_tiles(int64_t b, int64_t n, int tiles_x, int tiles_y, bool binning) {
  const bool lists_on = binning && n > 0 && use_tile_lists(n, int64_t(tiles_x) * tiles_y);
  return binning && n > 0 && !forward_warp_units(lists_on) && heavy_first_enabled(b * tiles_x * tiles_y);
}

void launch_rank_tiles(const unsigned long long* counts, int tiles, int* perm, cudaStream_t stream) {
  rank_tiles<<<(tiles + kRankWarps - 1) / kRankWarps, kRankWarps * 32, 0, stream>>>(counts, tiles, perm);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

Packed pack_cuda(const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& intrinsics, int H, int W,
                 int tiles_x, int tiles_y, float cutoff, bool binning, bool with_rects, bool depth_bounds,
                 unsigned long long* tile_counts, cudaStream_t stream) {
  const int64_t b = means.size(0), n = means.size(1);
  Packed p;
  p.kernels = at::empty({b * n * int64_t(sizeof(GpuKernel) / sizeof(float))}, means.options());
  if (with_rects) p.rects = at::empty({b * n * 4}, means.options().dtype(at::kInt));
  if (b * n == 0) return p;
  const int threads = 256;
  prepare_kernels<<<int((b * n + threads - 1) / threads), threads, 0, stream>>>(
      means.data_ptr<float>(), precisions.data_ptr<float>(), intrinsics.data_ptr<float>(), int(b), int(n), H, W,
      tiles_x, tiles_y, cutoff, binning, depth_bounds && with_rects, reinterpret_cast<GpuKernel*>(p.kernels.data_ptr<float>()),
      with_rects ? reinterpret_cast<int4*>(p.rects.data_ptr<int>()) : nullptr, tile_counts);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  return p;
}

}  // namespace cuda_detail

using namespace cuda_detail;

RenderForwardOut render_forward_cuda(
    const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& features, const at::Tensor& intrinsics,
    int64_t height, int64_t width, int64_t max_kernels, double cutoff, double near, double absorptivity,
    int64_t /*tile_size: fixed at 16 on CUDA*/, bool binning) {
  const int64_t dim = check_render_inputs(means, precisions, features, intrinsics);
  check_render_sizes(height, width, max_kernels, cutoff);
  check_cuda_inputs(means);
  const c10::cuda::CUDAGuard guard(means.device());
  const cudaStream_t stream = c10::cuda::getCurrentCUDAStream();
  const int64_t b = means.size(0), n = means.size(1);
  TORCH_CHECK_VALUE(b <= kMaxImages, "the CUDA kernels take at most ", kMaxImages, " images a call, got ", b);
  const int H = int(height), W = int(width), K = int(max_kernels), D = int(dim);
  auto opts = means.options();
  at::Tensor out_f = at::empty({b, H, W, dim}, opts);
  at::Tensor out_w = at::empty({b, H, W, K}, opts);
  at::Tensor out_i = at::empty({b, H, W, K}, opts.dtype(at::kInt));
  const int tiles_x = (W + kTile - 1) / kTile, tiles_y = (H + kTile - 1) / kTile;
  const int64_t tiles = b * tiles_x * tiles_y;
  if (b == 0) return {out_f, out_w, out_i, at::empty({0, n, kPackedFloats}, opts), at::empty({0}, opts.dtype(at::kInt))};
  const bool lists_on = binning && n > 0 && use_tile_lists(n, int64_t(tiles_x) * tiles_y);
  // Heavy first: tiles ranked by their kernel counts (from the binning's counting pass; on the
  // scan path that pass runs for the ranking alone).
  const bool warp_units = forward_warp_units(lists_on);  // render_warps
  const bool heavy_first = forward_ranks_tiles(b, n, tiles_x, tiles_y, binning);
  auto lopts = opts.dtype(at::kLong);
  at::Tensor counts, offsets, cursor, lists, perm;
  unsigned long long *counts_p = nullptr, *offsets_p = nullptr;
  long long capacity = 0;
  if (lists_on || heavy_first) {
    counts = at::zeros({tiles}, lopts);
    counts_p = reinterpret_cast<unsigned long long*>(counts.data_ptr<int64_t>());
  }
  if (lists_on) {
    offsets = at::empty({tiles}, lopts), cursor = at::zeros({tiles}, lopts);
    offsets_p = reinterpret_cast<unsigned long long*>(offsets.data_ptr<int64_t>());
    capacity = list_capacity(b, n, tiles);
    lists = at::empty({capacity}, opts.dtype(at::kInt));
  }
  // Depth order pays where tiles hold many kernels (the lists path, e.g. 550 a tile at W-scale:
  // 3.6 -> 1.9 ms forward on an H200); at the 3DNBF body (scan path) the sort cost more than it
  // saved (0.259 vs 0.240 ms). NBF_CUDA_DEPTH_ORDER=1 forces it on, 0 off. The bound needs l > 0.
  const char* order_env = std::getenv("NBF_CUDA_DEPTH_ORDER");
  const bool depth_order = near >= 0.0 && (order_env ? order_env[0] != '0' : lists_on);
  const Packed p = pack_cuda(means, precisions, intrinsics, H, W, tiles_x, tiles_y, float(cutoff), binning, true,
                             depth_order && !warp_units, counts_p, stream);
  // Handed to the backward (registration.cpp): the packed kernels, and the tile order, which is
  // the identity where the forward ranks no tiles (forward_ranks_tiles false: the backward then
  // ranks its own slot counts, or runs in block order).
  const at::Tensor packed_out = p.kernels.view({b, n, kPackedFloats});
  auto identity_order = [&] { return at::arange(tiles, opts.dtype(at::kInt)); };
  if (lists_on) {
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
  if (warp_units) {
    const GatherLayout gl = gather_layout(dim, {features.data_ptr()}, forward_max_lanes());
    const int blocks_x = (W + kWarpCols - 1) / kWarpCols, blocks_y = (H + kWarpRows - 1) / kWarpRows;
    const long long units = b * (long long)blocks_x * blocks_y;
    const size_t smem = size_t(kUnitWarps) * 32 * (1 + 2 * K) * sizeof(int);
    dispatch_cap(K, [&](auto cap) {
      constexpr int CAP = decltype(cap)::value;
      allow_smem(render_warps<CAP>, smem);
      render_warps<CAP><<<int((units + kUnitWarps - 1) / kUnitWarps), kUnitWarps * 32, smem, stream>>>(
          reinterpret_cast<const GpuKernel*>(p.kernels.data_ptr<float>()),
          reinterpret_cast<const int4*>(p.rects.data_ptr<int>()), intrinsics.data_ptr<float>(),
          features.data_ptr<float>(), features.dim() == 2, int(n), H, W, D, K, blocks_x, blocks_x * blocks_y, units,
          float(cutoff), float(near), float(absorptivity), gl, out_f.data_ptr<float>(), out_w.data_ptr<float>(),
          out_i.data_ptr<int>());
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
    return {out_f, out_w, out_i, packed_out, identity_order()};
  }
  if (heavy_first) {
    perm = at::empty({tiles}, opts.dtype(at::kInt));
    launch_rank_tiles(counts_p, int(tiles), perm.data_ptr<int>(), stream);
  }
  const TileLists tl = {offsets_p, counts_p, lists_on ? lists.data_ptr<int>() : nullptr, capacity, lists_on};
  const GatherLayout gl = gather_layout(dim, {features.data_ptr()}, forward_max_lanes());
  const dim3 grid(tiles_x, tiles_y, int(b));
  const bool cull = switched_on("NBF_CUDA_WARP_CULL");
  // Slot outputs from the staged columns (write_staged_slots; W-fit D = 128 forward 0.189 ms graph
  // against 0.193 per thread, H100, 4feb893); NBF_CUDA_FWD_STAGE_SLOTS=0: each thread its own.
  const bool stage_slots = switched_on("NBF_CUDA_FWD_STAGE_SLOTS");
  // The slot counts, then the depth sort's keys or (afterwards) the columns sw, sid, sp.
  const size_t smem = kThreads * sizeof(int) + std::max(size_t(kThreads) * K * (2 * sizeof(float) + sizeof(int)),
                                                        depth_order ? size_t(kSortMax) * sizeof(unsigned long long) : 0);
  // Register bound (ptxas, sm_90; the slot selection sets the peak with the column compositing):
  // CAP 10 at three CTAs an SM by default (80 registers, no spill; 112 unbounded), which evens out
  // tiles of unequal work; CAP 16 at three too (80, 64 bytes of spill; W-scale forward + backward
  // 2.80 ms against 2.92 at two CTAs, H200, ab98f74; 2.98 against 2.88 on an H100, f455a6f).
  // NBF_CUDA_FWD_MIN_BLOCKS=1 lifts both bounds, =2 bounds CAP 16 to two and leaves CAP 10
  // unbounded (W-fit 0.251 against 0.255 ms, H100, f455a6f), =4 tightens CAP 10 (64 registers,
  // 32 bytes of spill).
  const char* min_blocks_env = std::getenv("NBF_CUDA_FWD_MIN_BLOCKS");
  const int min_blocks = min_blocks_env ? std::atoi(min_blocks_env) : 0;  // 0: the defaults above
  auto launch = [&](auto kernel) {
    allow_smem(kernel, smem, /*max_carveout=*/true);
    kernel<<<grid, kThreads, smem, stream>>>(
        reinterpret_cast<const GpuKernel*>(p.kernels.data_ptr<float>()),
        reinterpret_cast<const int4*>(p.rects.data_ptr<int>()), tl, intrinsics.data_ptr<float>(),
        features.data_ptr<float>(), features.dim() == 2, int(n), H, W, D, K, tiles_x, float(cutoff), float(near),
        float(absorptivity), cull, depth_order, stage_slots, gl, out_f.data_ptr<float>(), out_w.data_ptr<float>(),
        out_i.data_ptr<int>(), heavy_first ? perm.data_ptr<int>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  dispatch_cap(K, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    if constexpr (CAP == 10) {
      if (min_blocks == 4) return launch(render_tiles<CAP, 4>);
      if (min_blocks == 0 || min_blocks == 3) return launch(render_tiles<CAP, 3>);
    }
    if constexpr (CAP == 16) {
      if (min_blocks == 2) return launch(render_tiles<CAP, 2>);
      if (min_blocks != 1) return launch(render_tiles<CAP, 3>);
    }
    launch(render_tiles<CAP, 1>);
  });
  return {out_f, out_w, out_i, packed_out, heavy_first ? perm : identity_order()};
}
}  // namespace nbf

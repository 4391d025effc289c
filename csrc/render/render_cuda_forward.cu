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
//   slot, a warp and the tile once all their pixels have.
//   Grids of at most kRankMax tiles (e.g. the 3DNBF body, 32 images at 80x80) run their tiles
//   busiest first (rank_tiles on the per-tile kernel counts), so that the light tiles fill the
//   tail instead of a busy one starting last.
//   A tile whose list segment ends past the lists' capacity (decided on the device, per tile)
//   scans all kernels of its image against their rectangles instead: slower, never truncated;
//   the other tiles keep their lists.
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
// larger count, or an equal count and a smaller index) is summed over its warp's lanes (a
// thread per tile walking all counts is latency-bound).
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
                                           bool ordered, int wx0, int wx1, int wy0, int wy1, int row,
                                           int col, const Vec3<float>& d, int K, float cutoff, float near, bool& done,
                                           float& kth, float (&keys)[CAP], int (&ids)[CAP]) {
  for (int j = 0; j < m; ++j) {
    const int4 r = chunk_rects[j];
    if (r.x > wx1 || r.z < wx0 || r.y > wy1 || r.w < wy0) continue;  // misses the warp's block (uniform)
    if (ordered) {
      if (chunk[j].zmin > kth) done = true;  // every later kernel's l is at least this bound
      if (__all_sync(0xffffffffu, done)) break;
    }
    if (done || col < r.x || col > r.z || row < r.y || row > r.w) continue;  // misses this pixel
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
                           const Vec3<float>& d, int K, float cutoff, float near, bool depth_order,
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
  // This tile's list, if its whole segment fits in the capacity (fill_tile_lists wrote it
  // then); otherwise all kernels of the image, filtered by their rectangles below.
  const long long self = (long long)b * T + tile;
  const bool use_lists = tl.enabled && tl.offsets[self] + tl.counts[self] <= (unsigned long long)tl.capacity;
  const long long begin = use_lists ? (long long)tl.offsets[self] : 0;
  const long long count = use_lists ? (long long)tl.counts[self] : N;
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
        scan_chunk<CAP>(chunk, chunk_rects, chunk_ids, min(kThreads, m - c0), true, wx0, wx1, wy0, wy1, row,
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
      scan_chunk<CAP>(chunk, chunk_rects, chunk_ids, chunk_n, false, wx0, wx1, wy0, wy1, row, col, d, K,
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

// A pixel's n selected slots (ids): their compositing weights, staged with the ids in this
// thread's shared-memory columns col_w / col_id (slot j at [j * kThreads]; empty slots 0 / 0)
// for the slot outputs and the feature gather. The slots' l, sqrt(s), e^{-q} sit in the columns
// during the compositing (col_w, col_id, col_p) so that it runs one copy of its pair code
// (composite_columns, render_math.h) with only the m-side in registers: far less code and
// fewer registers than register arrays for both sides. All threads of the warp call it.
template <int CAP>
__device__ __forceinline__ void composite_columns_and_stage(const GpuKernel* img, const Vec3<float>& d, int n,
                                                            int K, float absorptivity, bool inside,
                                                            const int (&ids)[CAP], float* col_w, int* col_id,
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
  if (!inside) return;
#pragma unroll
  for (int j = 0; j < CAP; ++j) {
    if (j < K) {
      col_w[j * kThreads] = j < n ? w[j] : 0.f;
      col_id[j * kThreads] = j < n ? ids[j] : 0;
    }
  }
}

// The tile's slot outputs (weights, ids; empty slots 0 / -1) from the staged columns (slot j of
// pixel thread t at sw / sid[j * kThreads + t]; slot counts sn[t]), tile row by tile row: the
// K slots of a row's pixels are contiguous in the outputs, so the stores coalesce (each thread
// writing its own K slots strides them by K floats).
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
    float near, float absorptivity, bool depth_order, GatherLayout gl,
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
                                 cutoff, near, depth_order, order, keys, ids);
  __syncthreads();  // the sort keys share memory with sw / sid
  composite_columns_and_stage<CAP>(packed + (long long)b * N, d, n, K, absorptivity, inside, ids, sw + threadIdx.x,
                                   sid + threadIdx.x, sp + threadIdx.x);
  sn[threadIdx.x] = inside ? n : -1;
  __syncthreads();
  write_staged_slots(sn, sw, sid, b, ty, tx, H, W, K, out_w, out_i);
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

// Rectangle tests per image (N x tiles) up to which tiles scan all kernels instead of lists.
constexpr long long kDirectScanMax = 1ll << 17;
// List entries allotted per kernel (and two per tile) by default, within [2^20, 2^28] entries:
// enough for kernels that span about four tiles on each side. A tile past the capacity scans
// instead (select_tile), so the choice trades memory against speed, never the result.
constexpr long long kListEntriesPerKernel = 16;

// NBF_CUDA_BINNING=lists|scan forces one way (tests compare them); unset or auto: by size.
bool use_tile_lists(long long n, long long tiles_per_image) {
  if (const char* env = std::getenv("NBF_CUDA_BINNING")) {
    if (std::string(env) == "lists") return true;
    if (std::string(env) == "scan") return false;
  }
  return n * tiles_per_image > kDirectScanMax;
}

// NBF_CUDA_LIST_CAPACITY=<entries> overrides the lists' capacity (tests force an overflow).
long long list_capacity(long long b, long long n, long long tiles) {
  if (const char* env = std::getenv("NBF_CUDA_LIST_CAPACITY")) return std::max(1ll, std::atoll(env));
  return std::min<long long>(std::max<long long>(1ll << 20, kListEntriesPerKernel * b * n + 2 * tiles), 1ll << 28);
}

bool forward_ranks_tiles(int64_t b, int64_t n, int tiles_x, int tiles_y, bool binning) {
  return binning && n > 0 && b * tiles_x * tiles_y <= kRankMax;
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

// The per-tile lists: exclusive scan of the counts into offsets, then the kernel ids into
// their tiles' segments (entries past the capacity are dropped; their tiles then scan).
TileLists build_tile_lists(const Packed& p, int64_t b, int64_t n, int tiles_x, int tiles_y, at::Tensor& counts,
                           std::vector<at::Tensor>& keep, cudaStream_t stream) {
  const int64_t tiles = b * tiles_x * tiles_y;
  auto lopts = counts.options();
  at::Tensor offsets = at::empty({tiles}, lopts), cursor = at::zeros({tiles}, lopts);
  const long long capacity = list_capacity(b, n, tiles);
  at::Tensor lists = at::empty({capacity}, lopts.dtype(at::kInt));
  auto* counts_p = reinterpret_cast<unsigned long long*>(counts.data_ptr<int64_t>());
  auto* offsets_p = reinterpret_cast<unsigned long long*>(offsets.data_ptr<int64_t>());
  size_t bytes = 0;
  cub::DeviceScan::ExclusiveSum(nullptr, bytes, counts_p, offsets_p, int(tiles), stream);
  at::Tensor temp = at::empty({int64_t(bytes) + 1}, lopts.dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceScan::ExclusiveSum(temp.data_ptr(), bytes, counts_p, offsets_p, int(tiles), stream));
  const int threads = 256;
  fill_tile_lists<<<int((b * n + threads - 1) / threads), threads, 0, stream>>>(
      reinterpret_cast<const int4*>(p.rects.data_ptr<int>()), int(b), int(n), tiles_x, tiles_y, offsets_p,
      reinterpret_cast<unsigned long long*>(cursor.data_ptr<int64_t>()), lists.data_ptr<int>(), capacity);
  C10_CUDA_KERNEL_LAUNCH_CHECK();
  keep = {offsets, lists};
  return {offsets_p, counts_p, lists.data_ptr<int>(), capacity, true};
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
  const bool heavy_first = forward_ranks_tiles(b, n, tiles_x, tiles_y, binning);
  at::Tensor counts, perm;
  if (lists_on || heavy_first) counts = at::zeros({tiles}, opts.dtype(at::kLong));
  auto* counts_p = counts.defined() ? reinterpret_cast<unsigned long long*>(counts.data_ptr<int64_t>()) : nullptr;
  // Depth order pays where tiles hold many kernels (the lists path); on the scan path (few
  // kernels a tile) its sort costs more than it saves. Its bound needs l > 0.
  const bool depth_order = near >= 0.0 && lists_on;
  const Packed p = pack_cuda(means, precisions, intrinsics, H, W, tiles_x, tiles_y, float(cutoff), binning, true,
                             depth_order, counts_p, stream);
  std::vector<at::Tensor> list_buffers;
  const TileLists tl = lists_on ? build_tile_lists(p, b, n, tiles_x, tiles_y, counts, list_buffers, stream)
                                : TileLists{nullptr, nullptr, nullptr, 0, false};
  if (heavy_first) {
    perm = at::empty({tiles}, opts.dtype(at::kInt));
    launch_rank_tiles(counts_p, int(tiles), perm.data_ptr<int>(), stream);
  }
  const GatherLayout gl = gather_layout(dim, {features.data_ptr()});
  const dim3 grid(tiles_x, tiles_y, int(b));
  // The slot counts, then the depth sort's keys or (afterwards) the columns sw, sid, sp.
  const size_t smem = kThreads * sizeof(int) + std::max(size_t(kThreads) * K * (2 * sizeof(float) + sizeof(int)),
                                                        depth_order ? size_t(kSortMax) * sizeof(unsigned long long) : 0);
  auto launch = [&](auto kernel) {
    allow_smem(kernel, smem, /*max_carveout=*/true);
    kernel<<<grid, kThreads, smem, stream>>>(
        reinterpret_cast<const GpuKernel*>(p.kernels.data_ptr<float>()),
        reinterpret_cast<const int4*>(p.rects.data_ptr<int>()), tl, intrinsics.data_ptr<float>(),
        features.data_ptr<float>(), features.dim() == 2, int(n), H, W, D, K, tiles_x, float(cutoff), float(near),
        float(absorptivity), depth_order, gl, out_f.data_ptr<float>(), out_w.data_ptr<float>(),
        out_i.data_ptr<int>(), heavy_first ? perm.data_ptr<int>() : nullptr);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  };
  // Register bound (ptxas, sm_90; the slot selection sets the peak): CAP 10 and 16 at three CTAs
  // an SM, which evens out tiles of unequal work; the rarer CAPs unbounded.
  dispatch_cap(K, [&](auto cap) {
    constexpr int CAP = decltype(cap)::value;
    if constexpr (CAP == 10 || CAP == 16) {
      launch(render_tiles<CAP, 3>);
    } else {
      launch(render_tiles<CAP, 1>);
    }
  });
  // Handed to the backward (registration.cpp): the packed kernels, and the tile order (the
  // identity where the forward ranks no tiles: the backward then ranks its own slot counts, or
  // runs in block order).
  const at::Tensor packed_out = p.kernels.view({b, n, kPackedFloats});
  return {out_f, out_w, out_i, packed_out, heavy_first ? perm : at::arange(tiles, opts.dtype(at::kInt))};
}
}  // namespace nbf

// Shared pieces of the CUDA backend (render_cuda_forward.cu, render_cuda_backward.cu,
// render_cuda_sort.cu): the packed kernel record, launch helpers and cross-file declarations.
#pragma once

#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <algorithm>
#include <climits>
#include <cstdint>
#include <cstdlib>
#include <initializer_list>
#include <mutex>
#include <utility>
#include <vector>
#include <type_traits>

#include "../common/checks.h"
#include "render.h"
#include "render_math.h"

namespace nbf {
namespace cuda_detail {

constexpr int kTile = 16;
constexpr int kThreads = kTile * kTile;
constexpr int kWarps = kThreads / 32;
constexpr int kHashSize = 512;  // per-tile table of distinct kernels in the geometry backward
constexpr int kHashProbes = 32;
constexpr int kGeo = 9;  // v (3) and g_A (6) per kernel

// Pixel (dy, dx) of thread t of a 16x16 tile CTA: warp w covers the 4x8 block at rows
// 4 (w / 2), columns 8 (w % 2), row-major within the warp. A squarer footprint than 2x16 rows,
// so fewer kernels' rectangles touch a warp (the forward skips the others warp-uniformly).
__device__ __forceinline__ int tile_dy(int t) { return ((t >> 6) << 2) | ((t & 31) >> 3); }
__device__ __forceinline__ int tile_dx(int t) { return (((t >> 5) & 1) << 3) | (t & 7); }
constexpr int kWarpRows = 4, kWarpCols = 8;
// Lanes a pixel (at most; fewer where D is small) of the forward's feature gather and the
// backward's dot products: at D = 128 four pixels a warp, four float4 a lane.
constexpr int kMaxLanesPerPixel = 8;

// The largest v of the warp (all lanes call it).
__device__ __forceinline__ int warp_max(int v) {
#if !defined(__CUDA_ARCH__) || __CUDA_ARCH__ >= 800
  return int(__reduce_max_sync(0xffffffffu, unsigned(v)));
#else
  for (int o = 16; o > 0; o >>= 1) v = max(v, __shfl_xor_sync(0xffffffffu, v, o));
  return v;
#endif
}

// Tile index of a pixel coordinate of a rectangle (-1 stays -1: the empty rectangle is
// (0, 0, -1, -1)).
__host__ __device__ __forceinline__ int tile_of(int v) { return v >= 0 ? v / kTile : -1; }

// The (image, tile row, tile column) this CTA of a (tiles_x, tiles_y, B) grid renders: its block
// index, or with a heavy-first order perm (rank_tiles) the tile perm[linear block index]: CTAs
// start in block order, so the busiest tiles start first and the light ones fill the tail.
__device__ __forceinline__ void cta_tile(const int* perm, int tiles_x, int& b, int& ty, int& tx) {
  if (!perm) {
    b = blockIdx.z, ty = blockIdx.y, tx = blockIdx.x;
    return;
  }
  const int per_image = tiles_x * gridDim.y;
  const int own = (blockIdx.z * gridDim.y + blockIdx.y) * gridDim.x + blockIdx.x;
  int lin = perm[own];
  if (lin < 0 || lin >= per_image * int(gridDim.z)) lin = own;  // a caller-given order is never trusted to index
  b = lin / per_image;
  const int r = lin - b * per_image;
  ty = r / tiles_x, tx = r - ty * tiles_x;
}

// zmin: depth_lower_bound (render_math.h) of the forward's candidates, rounded down, where the
// forward traverses tiles in depth order; 0 elsewhere (unused: the scan path, the backward).
struct alignas(16) GpuKernel {
  float mx, my, mz, valid;
  float axx, axy, axz, ayy;
  float ayz, azz, zmin, pad1;
};
// Floats of one packed kernel (render_forward's `packed` output is [B, N, kPackedFloats]).
constexpr int64_t kPackedFloats = int64_t(sizeof(GpuKernel) / sizeof(float));
static_assert(sizeof(GpuKernel) == 12 * sizeof(float), "nbf_ext/_fake.py assumes 12 floats a packed kernel");


__device__ __forceinline__ Vec3<float> kernel_mu(const GpuKernel& k) { return {k.mx, k.my, k.mz}; }
__device__ __forceinline__ Sym3<float> kernel_a(const GpuKernel& k) { return {k.axx, k.axy, k.axz, k.ayy, k.ayz, k.azz}; }

// Lanes of a warp split into groups of `lpp` lanes, one pixel per group; each lane owns
// channels [4 * (lane % lpp) + 4 * lpp * t] (float4 when D % 4 == 0, else scalar channels).
struct GatherLayout {
  int lpp;  // lanes per pixel: power of two in 1..32
  bool vec4;
};

// float4 channels need D % 4 == 0 and 16-byte aligned rows: a contiguous tensor can still start
// at an odd element offset (a view into a larger buffer), so the pointers are checked too.
// max_lpp bounds the lanes per pixel: the backward's dot products reduce over a pixel's lanes
// per slot (log2(lpp) shuffles each), so fewer lanes and more channels per lane cost less there.
inline GatherLayout gather_layout(int64_t d, std::initializer_list<const void*> rows, int max_lpp = kMaxLanesPerPixel) {
  bool vec4 = d % 4 == 0;
  for (const void* p : rows) vec4 = vec4 && (p == nullptr || reinterpret_cast<uintptr_t>(p) % 16 == 0);
  const int64_t units = vec4 ? d / 4 : d;
  int lpp = 1;
  while (lpp < max_lpp && lpp < units) lpp *= 2;
  return {lpp, vec4};
}

// Images go to gridDim.z of the tile launches.
constexpr int64_t kMaxImages = 65535;

inline void check_cuda_inputs(const at::Tensor& means) {
  TORCH_CHECK_VALUE(means.is_cuda(), "expected CUDA tensors");
  TORCH_CHECK_VALUE(means.scalar_type() == at::kFloat,
                    "the CUDA kernels take float32 (got ", means.scalar_type(), "); use render_reference for float64");
}

struct Packed {
  at::Tensor kernels, rects;
};

// Pack mu / A_sym / validity and (with_rects) the inclusive pixel rectangle of every (image,
// kernel): the whole image without binning, (0, 0, -1, -1) for an invalid kernel; with
// tile_counts, also count the kernels of each tile (atomics). In render_cuda_forward.cu.
Packed pack_cuda(const at::Tensor& means, const at::Tensor& precisions, const at::Tensor& intrinsics, int H, int W,
                 int tiles_x, int tiles_y, float cutoff, bool binning, bool with_rects, bool depth_bounds,
                 unsigned long long* tile_counts, cudaStream_t stream);

// Heavy-first tile order for grids of at most kRankMax tiles (all images): perm[rank] = tile,
// rank by descending work count (ties by tile index), one warp per tile, no host sync.
// In render_cuda_forward.cu.
constexpr int kRankMax = 2048;
void launch_rank_tiles(const unsigned long long* counts, int tiles, int* perm, cudaStream_t stream);
// Whether the forward ranks its tiles (then the order it returns is that ranking, else the
// identity): the backward asks the same to tell which order it was given. In render_cuda_forward.cu.
bool forward_ranks_tiles(int64_t b, int64_t n, int tiles_x, int tiles_y, bool binning);

// Before a launch with `bytes` of dynamic shared memory on the current device: opt in where
// static plus dynamic passes the default 48 KB, and with max_carveout (once per kernel and
// device) ask for the largest shared-memory carveout, so
// that as many CTAs share an SM as their registers allow (the driver otherwise picked 132-168 KB
// configurations that held two of the forward's CTAs). Attributes are per device context, so
// the cache is keyed by (device, kernel).
template <typename Kernel>
void allow_smem(Kernel kernel, size_t bytes, bool max_carveout = false) {
  struct Entry {
    int device;
    const void* key;
    size_t fixed, opted;
  };
  static std::mutex mutex;
  static std::vector<Entry> seen;  // per (device, kernel) of this signature
  int device = 0;
  C10_CUDA_CHECK(cudaGetDevice(&device));
  const std::lock_guard<std::mutex> lock(mutex);
  const void* key = reinterpret_cast<const void*>(kernel);
  auto it = std::find_if(seen.begin(), seen.end(), [&](const Entry& e) { return e.key == key && e.device == device; });
  if (it == seen.end()) {
    cudaFuncAttributes attr;
    C10_CUDA_CHECK(cudaFuncGetAttributes(&attr, kernel));
    if (max_carveout)
      C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributePreferredSharedMemoryCarveout,
                                          int(cudaSharedmemCarveoutMaxShared)));
    seen.push_back({device, key, attr.sharedSizeBytes, 0});
    it = seen.end() - 1;
  }
  if (it->fixed + bytes > 48 * 1024 && bytes > it->opted) {
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, int(bytes)));
    it->opted = bytes;
  }
}

struct Segments {
  at::Tensor values;   // [slots] int32 slot ids grouped by row, ascending within a row
  at::Tensor offsets;  // [rows + 1] int32
};

// Slot ids grouped by row (image * N + kernel, or kernel alone when by_kernel) in slot order,
// through a stable radix sort; with prefix_only, slots after a gap of their pixel are left out.
// In render_cuda_sort.cu.
Segments kernel_major_cuda(const at::Tensor& indices, int N, bool by_kernel, bool prefix_only, cudaStream_t stream);

// sums [rows, D] (and wsums [rows] unless null) of w * img[pixel] over each row's slots.
void launch_reduce_features(const Segments& seg, int rows, int K, const float* weights, const float* img, int D,
                            float* sums, float* wsums, cudaStream_t stream);

}  // namespace cuda_detail
}  // namespace nbf

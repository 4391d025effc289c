// Host/device qualifiers shared by the CPU (g++) and CUDA (nvcc) builds.
#pragma once

#if defined(__CUDACC__) || defined(__HIPCC__)
#define NBF_HD __host__ __device__ __forceinline__
#else
#define NBF_HD inline
#endif

namespace nbf {

// Largest K (slots per pixel) any backend supports; per-pixel state lives in arrays of this size.
constexpr int kMaxSlots = 32;

}  // namespace nbf

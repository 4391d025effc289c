// Host/device qualifiers shared by the CPU (g++) and CUDA (nvcc) builds.
#pragma once

#if defined(__CUDACC__) || defined(__HIPCC__)
#define NBF_HD __host__ __device__ __forceinline__
#else
#define NBF_HD inline
#endif

#include <type_traits>

namespace nbf {

// Calls f(std::integral_constant<int, CAP>) with the smallest compiled slot capacity CAP >= k
// (host code of both backends; per-pixel arrays are sized by CAP so loops can be unrolled).
template <typename F>
inline void dispatch_cap(int k, F&& f) {
  if (k <= 1) f(std::integral_constant<int, 1>{});
  else if (k <= 4) f(std::integral_constant<int, 4>{});
  else if (k <= 10) f(std::integral_constant<int, 10>{});
  else if (k <= 16) f(std::integral_constant<int, 16>{});
  else f(std::integral_constant<int, 32>{});
}

// Largest K (slots per pixel) any backend supports; per-pixel state lives in arrays of this size.
constexpr int kMaxSlots = 32;

}  // namespace nbf

// Small helpers shared by the CPU kernels.
#pragma once

#include <ATen/ATen.h>

#if defined(__linux__)
#include <sys/mman.h>
#endif

// Hot loops are compiled for AVX-512, AVX2+FMA and baseline x86-64, chosen once at load time by the
// CPU (GCC/Clang function multiversioning), so one build runs everywhere and fast where it can.
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__)) && !defined(__CUDACC__)
#define DCVSM_SIMD_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define DCVSM_SIMD_CLONES
#endif

namespace dcvsm_ext {
namespace cpu {

// A fresh output tensor. Cost volumes run to hundreds of MB, and writing freshly mapped memory
// page by page costs as much as computing it: for large outputs we ask the kernel for huge pages
// before the first touch (a hint; where it is refused nothing changes).
inline at::Tensor empty_output(at::IntArrayRef sizes, const at::TensorOptions& options) {
  auto out = at::empty(sizes, options);
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t(1) << 21;
  const auto bytes = static_cast<uintptr_t>(out.nbytes());
  if (bytes >= 8 * kHuge) {
    const auto begin = reinterpret_cast<uintptr_t>(out.data_ptr());
    const uintptr_t first = (begin + kHuge - 1) & ~(kHuge - 1), last = (begin + bytes) & ~(kHuge - 1);
    if (last > first) madvise(reinterpret_cast<void*>(first), last - first, MADV_HUGEPAGE);
  }
#endif
  return out;
}

}  // namespace cpu
}  // namespace dcvsm_ext

// Small helpers shared by the CUDA kernels.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/OpMathType.h>
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>

#include <cstdint>
#include <limits>

// The CUDA kernels take float32, float64, float16 and bfloat16; they accumulate in
// at::opmath_type<scalar_t> (float for the 16-bit types, and for float; double for double).
#define DCVSM_DISPATCH_FLOATING_TYPES(TYPE, NAME, ...) \
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, TYPE, NAME, __VA_ARGS__)

namespace dcvsm_ext {
namespace cuda {

inline void check_cuda(const char* op, const char* name, const at::Tensor& t) {
  TORCH_CHECK_VALUE(t.is_cuda(), op, ": ", name, " must be a CUDA tensor, got one on ", t.device());
}

// Sizes the kernels index with 32-bit ints (element offsets are 64-bit).
inline int checked_int(const char* op, int64_t value) {
  TORCH_CHECK_VALUE(value <= std::numeric_limits<int>::max(), op, ": size ", value, " is too large");
  return static_cast<int>(value);
}

inline int64_t ceil_div(int64_t a, int64_t b) { return (a + b - 1) / b; }

inline cudaStream_t current_stream() { return c10::cuda::getCurrentCUDAStream(); }

// One-dimensional grids: blockIdx.x reaches 2^31 - 1, the other dimensions only 65535.
inline unsigned int grid_size(const char* op, int64_t blocks) {
  TORCH_CHECK_VALUE(blocks <= std::numeric_limits<int>::max(), op, ": input too large (", blocks, " blocks)");
  return static_cast<unsigned int>(blocks);
}

// Above 48 KB a kernel's dynamic shared memory must be allowed explicitly (float64 tiles only).
template <typename Kernel>
void allow_shared_memory(Kernel kernel, size_t bytes) {
  if (bytes > 48 * 1024)
    C10_CUDA_CHECK(cudaFuncSetAttribute(kernel, cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(bytes)));
}

// Four consecutive elements moved as one access (16 bytes for float, 8 for half) where aligned.
template <typename T>
struct alignas(4 * sizeof(T)) Vec4 {
  T v[4];
};

template <typename T>
__device__ __forceinline__ Vec4<T> load4(const T* p) {
  return *reinterpret_cast<const Vec4<T>*>(p);
}

template <typename T>
__device__ __forceinline__ void store4(T* p, const Vec4<T>& value) {
  *reinterpret_cast<Vec4<T>*>(p) = value;
}

// conv_epilogue's activation (also conv3x3_winograd's): LeakyReLU as torch computes it, and for slope 0
// ReLU's 0 even at -inf (where v * 0 would be NaN); NaN stays NaN.
template <typename T>
__device__ __forceinline__ T activation(T v, T slope) {
  return v > T(0) || v != v ? v : (slope == T(0) ? T(0) : v * slope);
}

// exp and sqrt in the accumulation type (the float functions for float, the double ones for double).
__device__ __forceinline__ float exp_acc(float x) { return expf(x); }
__device__ __forceinline__ double exp_acc(double x) { return exp(x); }
__device__ __forceinline__ float sqrt_acc(float x) { return sqrtf(x); }
__device__ __forceinline__ double sqrt_acc(double x) { return sqrt(x); }

}  // namespace cuda
}  // namespace dcvsm_ext

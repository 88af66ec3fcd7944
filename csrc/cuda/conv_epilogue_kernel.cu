// conv_epilogue on the GPU: out = act(x + bias[c] (+ residual)), act = LeakyReLU(negative_slope) or none.
// One pass over x where the unfused ops take two or three (a broadcast bias add, which PyTorch runs
// unvectorised on channels-last tensors, then the activation and the residual add). The sums are in
// at::opmath_type (float for the 16-bit types) and rounded once, so for float32 and float64 they are the
// unfused ops' numbers and for float16 / bfloat16 one rounding closer to exact.
#include <torch/library.h>

#include "../epilogue.h"
#include "cuda_utils.cuh"

namespace dcvsm_ext {
namespace {

using cuda::ceil_div;
using cuda::current_stream;

constexpr int kThreads = 256;

// LeakyReLU as torch computes it, and for slope 0 ReLU's 0 even at -inf (where v * 0 would be NaN).
template <typename T>
__device__ __forceinline__ T activation(T v, T slope) {
  return v > T(0) || v != v ? v : (slope == T(0) ? T(0) : v * slope);
}

constexpr int kPerThread = 4;

// Thread t: elements [4 t, 4 t + 4) of the dense tensor, with 16-byte (8 for 16-bit types) accesses
// where `vectorised` (the three pointers aligned); the channel is stepped along from the first element.
template <typename scalar_t, bool kResidual, bool kVectorised>
__global__ void epilogue_kernel(const scalar_t* __restrict__ x, const scalar_t* __restrict__ bias,
                                const scalar_t* __restrict__ residual, scalar_t* __restrict__ out, int64_t n,
                                int64_t channels, int64_t inner, bool act, at::opmath_type<scalar_t> slope) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t first = (blockIdx.x * int64_t(blockDim.x) + threadIdx.x) * kPerThread;
  if (first >= n) return;
  int64_t c = (first / inner) % channels, r = first % inner;
  const bool full = first + kPerThread <= n;
  cuda::Vec4<scalar_t> xs, rs, result;
  if (kVectorised && full) {
    xs = cuda::load4(x + first);
    if (kResidual) rs = cuda::load4(residual + first);
  } else {
#pragma unroll
    for (int t = 0; t < kPerThread; ++t) {
      xs.v[t] = first + t < n ? x[first + t] : scalar_t(0);
      if (kResidual) rs.v[t] = first + t < n ? residual[first + t] : scalar_t(0);
    }
  }
#pragma unroll
  for (int t = 0; t < kPerThread; ++t) {
    acc_t v = static_cast<acc_t>(xs.v[t]) + static_cast<acc_t>(bias[c]);
    if (kResidual) v = v + static_cast<acc_t>(rs.v[t]);
    result.v[t] = static_cast<scalar_t>(act ? activation(v, slope) : v);
    if (++r == inner) {
      r = 0;
      if (++c == channels) c = 0;
    }
  }
  if (kVectorised && full) {
    cuda::store4(out + first, result);
  } else {
#pragma unroll
    for (int t = 0; t < kPerThread; ++t)
      if (first + t < n) out[first + t] = result.v[t];
  }
}

template <typename scalar_t>
bool aligned(const scalar_t* p) {
  return reinterpret_cast<uintptr_t>(p) % sizeof(cuda::Vec4<scalar_t>) == 0;
}

at::Tensor conv_epilogue(const at::Tensor& x_in, const at::Tensor& bias_in, const c10::optional<at::Tensor>& residual_in,
                         c10::optional<double> negative_slope) {
  const char* op = "conv_epilogue";
  cuda::check_cuda(op, "x", x_in);
  const c10::cuda::CUDAGuard guard(x_in.device());
  auto a = epilogue_args(op, x_in, bias_in, residual_in, negative_slope);
  const int64_t n = a.x.numel();
  if (n == 0) return a.out;
  const auto blocks = cuda::grid_size(op, ceil_div(ceil_div(n, kPerThread), kThreads));
  DCVSM_DISPATCH_FLOATING_TYPES(a.x.scalar_type(), "conv_epilogue", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* x = a.x.const_data_ptr<scalar_t>();
    const scalar_t* bias = a.bias.const_data_ptr<scalar_t>();
    const scalar_t* residual = a.residual.defined() ? a.residual.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* out = a.out.mutable_data_ptr<scalar_t>();
    const bool act = negative_slope.has_value();
    const auto slope = static_cast<acc_t>(act ? *negative_slope : 0.0);
    const bool vectorised = aligned(x) && aligned(out) && (residual == nullptr || aligned(residual));
    const auto launch = [&](auto kernel) {
      kernel<<<blocks, kThreads, 0, current_stream()>>>(x, bias, residual, out, n, a.channels, a.inner, act, slope);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    if (residual != nullptr)
      vectorised ? launch(epilogue_kernel<scalar_t, true, true>) : launch(epilogue_kernel<scalar_t, true, false>);
    else
      vectorised ? launch(epilogue_kernel<scalar_t, false, true>) : launch(epilogue_kernel<scalar_t, false, false>);
  });
  return a.out;
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) { m.impl("conv_epilogue", &conv_epilogue); }

}  // namespace dcvsm_ext

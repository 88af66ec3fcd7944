// conv_epilogue on the GPU: out = act(x + bias[c] (+ residual)), act = LeakyReLU(negative_slope) or none.
// One pass over x where the unfused ops take two or three (a broadcast bias add, which PyTorch runs
// unvectorised on channels-last tensors, then the activation and the residual add). The sums are in
// at::opmath_type (float for the 16-bit types) and rounded once, so for float32 and float64 they are the
// unfused ops' numbers and for float16 / bfloat16 one rounding closer to exact.
#include <torch/library.h>

#include "../epilogue.h"
#include "cuda_utils.cuh"

// Not self-contained (needs c10 macros and <cstdint>), hence after the headers above.
#include <ATen/cuda/detail/IntegerDivider.cuh>

namespace dcvsm_ext {
namespace {

using at::cuda::detail::IntDivider;
using cuda::ceil_div;
using cuda::current_stream;

constexpr int kThreads = 256;

// 16 consecutive bytes, moved as one access: 4 floats, 8 halves / bfloat16, 2 doubles.
template <typename T>
struct alignas(16) Pack {
  static constexpr int kSize = 16 / sizeof(T);
  T v[kSize];
};

// Thread t: elements [k t, k t + k) of the dense tensor, k = Pack::kSize, as 16-byte accesses where
// `aligned` (x, residual and out all on 16-byte boundaries) and the k elements are all inside, else
// element by element. The work per element has to stay small for the 16-bit types (8 elements per
// access), so the channel is divided out once per thread and stepped along, and index_t is 32-bit
// whenever n allows, which makes the two divisions a multiply-shift each (IntDivider<unsigned int>).
template <typename scalar_t, typename index_t, bool kResidual>
__global__ void __launch_bounds__(kThreads)
    epilogue_kernel(const scalar_t* __restrict__ x, const scalar_t* __restrict__ bias,
                    const scalar_t* __restrict__ residual, scalar_t* __restrict__ out, index_t n,
                    IntDivider<index_t> by_inner, IntDivider<index_t> by_channels, bool aligned, bool act,
                    at::opmath_type<scalar_t> slope) {
  using acc_t = at::opmath_type<scalar_t>;
  using P = Pack<scalar_t>;
  constexpr int k = P::kSize;
  // No wrap-around: the grid ends less than one block of packs past n, below 2^32 for 32-bit indices.
  const index_t first = (index_t(blockIdx.x) * kThreads + threadIdx.x) * k;
  if (first >= n) return;
  const index_t inner = by_inner.divisor, channels = by_channels.divisor;
  const auto run = by_inner.divmod(first);  // first < n <= INT32_MAX, as IntDivider<unsigned int> needs
  index_t r = run.mod, c = by_channels.mod(run.div);
  const index_t left = n - first;  // elements of this thread inside the tensor: k unless it is the last
  const bool whole = aligned && left >= index_t(k);
  P xs, rs, result;
  if (whole) {
    xs = *reinterpret_cast<const P*>(x + first);
    if (kResidual) rs = *reinterpret_cast<const P*>(residual + first);
  } else {
#pragma unroll
    for (int t = 0; t < k; ++t) {
      xs.v[t] = rs.v[t] = scalar_t(0);
      if (index_t(t) < left) {
        xs.v[t] = x[first + t];
        if (kResidual) rs.v[t] = residual[first + t];
      }
    }
  }
#pragma unroll
  for (int t = 0; t < k; ++t) {
    // bias is read through the read-only cache (const __restrict__): a few lines, hit by every thread.
    acc_t v = static_cast<acc_t>(xs.v[t]) + static_cast<acc_t>(bias[c]);
    if (kResidual) v = v + static_cast<acc_t>(rs.v[t]);
    result.v[t] = static_cast<scalar_t>(act ? cuda::activation(v, slope) : v);
    if (++r == inner) {  // c stays in [0, channels) even past n, so the padding reads a real bias
      r = 0;
      if (++c == channels) c = 0;
    }
  }
  if (whole) {
    *reinterpret_cast<P*>(out + first) = result;
  } else {
#pragma unroll
    for (int t = 0; t < k; ++t)
      if (index_t(t) < left) out[first + t] = result.v[t];
  }
}

template <typename scalar_t>
bool aligned16(const scalar_t* p) {
  return reinterpret_cast<uintptr_t>(p) % sizeof(Pack<scalar_t>) == 0;
}

at::Tensor conv_epilogue(const at::Tensor& x_in, const at::Tensor& bias_in, const c10::optional<at::Tensor>& residual_in,
                         c10::optional<double> negative_slope) {
  const char* op = "conv_epilogue";
  cuda::check_cuda(op, "x", x_in);
  const c10::cuda::CUDAGuard guard(x_in.device());
  auto a = epilogue_args(op, x_in, bias_in, residual_in, negative_slope);
  const int64_t n = a.x.numel();
  if (n == 0) return a.out;
  DCVSM_DISPATCH_FLOATING_TYPES(a.x.scalar_type(), "conv_epilogue", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const scalar_t* x = a.x.const_data_ptr<scalar_t>();
    const scalar_t* bias = a.bias.const_data_ptr<scalar_t>();
    const scalar_t* residual = a.residual.defined() ? a.residual.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* out = a.out.mutable_data_ptr<scalar_t>();
    const bool act = negative_slope.has_value();
    const auto slope = static_cast<acc_t>(act ? *negative_slope : 0.0);
    const bool aligned = aligned16(x) && aligned16(out) && (residual == nullptr || aligned16(residual));
    const auto blocks = cuda::grid_size(op, ceil_div(ceil_div(n, Pack<scalar_t>::kSize), kThreads));
    const auto launch = [&](auto index) {
      using index_t = decltype(index);
      const auto kernel =
          residual != nullptr ? &epilogue_kernel<scalar_t, index_t, true> : &epilogue_kernel<scalar_t, index_t, false>;
      kernel<<<blocks, kThreads, 0, current_stream()>>>(
          x, bias, residual, out, static_cast<index_t>(n), IntDivider<index_t>(static_cast<index_t>(a.inner)),
          IntDivider<index_t>(static_cast<index_t>(a.channels)), aligned, act, slope);
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    };
    // inner, channels <= n; n <= INT32_MAX keeps every index (and IntDivider's dividends) in range.
    if (n <= std::numeric_limits<int32_t>::max())
      launch(0u);
    else
      launch(int64_t{0});
  });
  return a.out;
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) { m.impl("conv_epilogue", &conv_epilogue); }

}  // namespace dcvsm_ext

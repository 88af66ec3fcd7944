// conv_epilogue on the CPU: out = act(x + bias[c] (+ residual)), act = LeakyReLU(negative_slope) or none,
// in the operation order and rounding of the unfused torch ops (one rounding per add, then the activation).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "../epilogue.h"

namespace dcvsm_ext {
namespace {

// LeakyReLU as torch computes it, and for slope 0 ReLU's 0 even at -inf (where v * 0 would be NaN).
template <typename T>
inline T activation(T v, T slope) {
  return v > T(0) || v != v ? v : (slope == T(0) ? T(0) : v * slope);
}

at::Tensor conv_epilogue(const at::Tensor& x_in, const at::Tensor& bias_in, const c10::optional<at::Tensor>& residual_in,
                         c10::optional<double> negative_slope) {
  auto a = epilogue_args("conv_epilogue", x_in, bias_in, residual_in, negative_slope);
  const int64_t n = a.x.numel(), C = a.channels, inner = a.inner;
  if (n == 0) return a.out;
  AT_DISPATCH_FLOATING_TYPES(a.x.scalar_type(), "conv_epilogue", [&] {
    const scalar_t* x = a.x.const_data_ptr<scalar_t>();
    const scalar_t* bias = a.bias.const_data_ptr<scalar_t>();
    const scalar_t* residual = a.residual.defined() ? a.residual.const_data_ptr<scalar_t>() : nullptr;
    scalar_t* out = a.out.mutable_data_ptr<scalar_t>();
    const bool act = negative_slope.has_value();
    const auto slope = static_cast<scalar_t>(act ? *negative_slope : 0.0);
    at::parallel_for(0, n, 1 << 14, [&](int64_t begin, int64_t end) {
      // The channel of element i, stepped along rather than divided out per element.
      int64_t c = (begin / inner) % C, r = begin % inner;
      for (int64_t i = begin; i < end; ++i) {
        scalar_t v = x[i] + bias[c];
        if (residual) v = v + residual[i];
        out[i] = act ? activation(v, slope) : v;
        if (++r == inner) {
          r = 0;
          if (++c == C) c = 0;
        }
      }
    });
  });
  return a.out;
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) { m.impl("conv_epilogue", &conv_epilogue); }

}  // namespace dcvsm_ext

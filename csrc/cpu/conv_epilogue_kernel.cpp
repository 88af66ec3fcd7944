// conv_epilogue on the CPU: out = act(x + bias[c] (+ residual)), act = LeakyReLU(negative_slope) or none,
// in the operation order and rounding of the unfused torch ops (one rounding per add, then the activation).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>

#include "../epilogue.h"
#include "epilogue_row.h"

namespace dcvsm_ext {
namespace {

template <typename scalar_t, bool kChannelsInRow, bool kResidual, bool kAct>
void epilogue_rows(const EpilogueArgs& a, scalar_t slope) {
  const scalar_t* x = a.x.const_data_ptr<scalar_t>();
  const scalar_t* bias = a.bias.const_data_ptr<scalar_t>();
  const scalar_t* residual = kResidual ? a.residual.const_data_ptr<scalar_t>() : nullptr;
  scalar_t* out = a.out.mutable_data_ptr<scalar_t>();
  const int64_t len = kChannelsInRow ? a.channels : a.inner, rows = a.x.numel() / len;
  at::parallel_for(0, rows, std::max<int64_t>(1, (1 << 14) / len), [&](int64_t begin, int64_t end) {
    for (int64_t row = begin; row < end; ++row) {
      const int64_t o = row * len;
      cpu::epilogue_row<scalar_t, kChannelsInRow, kResidual, kAct>(x + o, kResidual ? residual + o : nullptr,
                                                                   kChannelsInRow ? bias : bias + row % a.channels,
                                                                   out + o, len, slope);
    }
  });
}

at::Tensor conv_epilogue(const at::Tensor& x_in, const at::Tensor& bias_in, const c10::optional<at::Tensor>& residual_in,
                         c10::optional<double> negative_slope) {
  auto a = epilogue_args("conv_epilogue", x_in, bias_in, residual_in, negative_slope);
  if (a.x.numel() == 0) return a.out;
  // inner == 1: channels-last, rows are pixels; else contiguous, rows are (batch, channel) planes.
  const bool pixels = a.inner == 1, residual = a.residual.defined(), act = negative_slope.has_value();
  AT_DISPATCH_FLOATING_TYPES(a.x.scalar_type(), "conv_epilogue", [&] {
    const auto slope = static_cast<scalar_t>(act ? *negative_slope : 0.0);
    // The eight (layout, residual, activation) cases as template arguments, so each row loop is branch-free.
    const auto run = [&](auto in_row, auto with_residual, auto with_act) {
      epilogue_rows<scalar_t, decltype(in_row)::value, decltype(with_residual)::value, decltype(with_act)::value>(a, slope);
    };
    using T = std::true_type;
    using F = std::false_type;
    if (pixels) {
      residual ? (act ? run(T{}, T{}, T{}) : run(T{}, T{}, F{})) : (act ? run(T{}, F{}, T{}) : run(T{}, F{}, F{}));
    } else {
      residual ? (act ? run(F{}, T{}, T{}) : run(F{}, T{}, F{})) : (act ? run(F{}, F{}, T{}) : run(F{}, F{}, F{}));
    }
  });
  return a.out;
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) { m.impl("conv_epilogue", &conv_epilogue); }

}  // namespace dcvsm_ext

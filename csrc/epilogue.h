// What the CPU and CUDA kernels of conv_epilogue share: the checks, the layout they compute in, the output.
#pragma once

#include <ATen/ATen.h>

#include "checks.h"

namespace dcvsm_ext {

// conv_epilogue's operands, dense in one layout: x's own when x is dense channels-last (NHWC, NDHWC),
// else contiguous (a strided x is copied once). `inner` is the run of elements that share a channel:
// 1 for channels-last, the spatial size for contiguous, so element i has channel (i / inner) % channels.
struct EpilogueArgs {
  at::Tensor x, bias, residual, out;  // residual undefined when there is none
  int64_t channels, inner;
};

inline EpilogueArgs epilogue_args(const char* op, const at::Tensor& x_in, const at::Tensor& bias,
                                  const c10::optional<at::Tensor>& residual, c10::optional<double> negative_slope) {
  check_epilogue(op, x_in, bias, residual, negative_slope);
  auto format = x_in.suggest_memory_format();
  const bool channels_last = format != at::MemoryFormat::Contiguous && x_in.is_contiguous(format);
  if (!channels_last) format = at::MemoryFormat::Contiguous;
  EpilogueArgs args;
  args.x = x_in.contiguous(format);
  args.bias = bias.contiguous();
  if (residual.has_value()) args.residual = residual->contiguous(format);
  args.out = at::empty(x_in.sizes(), x_in.options().memory_format(format));
  args.channels = x_in.size(1);
  const int64_t outer = x_in.size(0) * x_in.size(1);
  args.inner = channels_last || outer == 0 ? 1 : x_in.numel() / outer;
  return args;
}

}  // namespace dcvsm_ext

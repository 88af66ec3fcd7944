// Concatenation volume on the CPU: channels [0, C) hold the left features at every disparity and every
// x; channels [C, 2C) hold the right features shifted by d, 0 where x < d.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>

#include "../checks.h"
#include "cpu_utils.h"

namespace dcvsm_ext {
namespace {

at::Tensor concat_volume(const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp) {
  check_feature_pair("concat_volume", left_in, right_in, max_disp, 1);
  const auto left = left_in.contiguous(), right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3), D = max_disp;
  auto volume = cpu::empty_output({B, 2 * C, D, H, W}, left.options());
  AT_DISPATCH_FLOATING_TYPES(left.scalar_type(), "concat_volume", [&] {
    const scalar_t* l = left.const_data_ptr<scalar_t>();
    const scalar_t* r = right.const_data_ptr<scalar_t>();
    scalar_t* out = volume.mutable_data_ptr<scalar_t>();
    const int64_t plane = H * W;
    // One task per output plane (batch, channel of 2C, disparity), written front to back.
    at::parallel_for(0, B * 2 * C * D, 1, [&](int64_t begin, int64_t end) {
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / (2 * C * D), channel = (task / D) % (2 * C), d = task % D;
        scalar_t* o = out + task * plane;
        if (channel < C) {
          const scalar_t* src = l + (b * C + channel) * plane;
          std::copy(src, src + plane, o);
          continue;
        }
        const scalar_t* src = r + (b * C + channel - C) * plane;
        const int64_t shift = std::min(d, W);
        for (int64_t y = 0; y < H; ++y) {
          std::fill(o + y * W, o + y * W + shift, scalar_t(0));
          std::copy(src + y * W, src + y * W + W - shift, o + y * W + shift);
        }
      }
    });
  });
  return volume;
}

std::tuple<at::Tensor, at::Tensor> concat_volume_backward(const at::Tensor& grad_in) {
  check_floating("concat_volume_backward", "grad_volume", grad_in, 5);
  TORCH_CHECK_VALUE(grad_in.size(1) % 2 == 0, "concat_volume_backward: grad_volume must have 2C channels, got ",
                    grad_in.size(1));
  const auto grad = grad_in.contiguous();
  const int64_t B = grad.size(0), C = grad.size(1) / 2, D = grad.size(2), H = grad.size(3), W = grad.size(4);
  auto grad_left = at::empty({B, C, H, W}, grad.options());
  auto grad_right = at::empty({B, C, H, W}, grad.options());
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "concat_volume_backward", [&] {
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    scalar_t* gl_all = grad_left.mutable_data_ptr<scalar_t>();
    scalar_t* gr_all = grad_right.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, B * C * H, 1, [&](int64_t begin, int64_t end) {
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / (C * H), c = (task / H) % C, y = task % H;
        scalar_t* __restrict__ gl = gl_all + task * W;
        scalar_t* __restrict__ gr = gr_all + task * W;
        std::fill(gl, gl + W, scalar_t(0));
        std::fill(gr, gr + W, scalar_t(0));
        for (int64_t d = 0; d < D; ++d) {
          const scalar_t* __restrict__ gleft = g + (((b * 2 * C + c) * D + d) * H + y) * W;
          const scalar_t* __restrict__ gright = g + (((b * 2 * C + C + c) * D + d) * H + y) * W;
          for (int64_t x = 0; x < W; ++x) gl[x] += gleft[x];
          for (int64_t x = d; x < W; ++x) gr[x - d] += gright[x];
        }
      }
    });
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) {
  m.impl("concat_volume", &concat_volume);
  m.impl("concat_volume_backward", &concat_volume_backward);
}

}  // namespace dcvsm_ext

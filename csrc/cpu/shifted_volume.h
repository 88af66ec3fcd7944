// The loop shared by the correlation-like volumes on the CPU (gwc, gwc_subtract, norm_correlation):
//   volume[b, g, d, y, x] = scale * sum over the channels c of group g of cost(left[b, c, y, x], right[b, c, y, x - d])
// for x >= d, and 0 for x < d. One task owns one (batch, group, row): it writes that row of the volume
// for every disparity in the forward, and that row of the group's channels of both gradients in the
// backward, so no two tasks write the same element. The inner loops run over x and vectorise.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <tuple>
#include <vector>

#include "../checks.h"
#include "cpu_utils.h"

namespace dcvsm_ext {
namespace cpu {

struct Shape {
  int64_t batch, channels, height, width, groups, disparities;
  int64_t per_group() const { return channels / groups; }
  int64_t rows() const { return batch * groups * height; }
};

inline Shape shape_of(const at::Tensor& left, int64_t max_disp, int64_t num_groups) {
  return {left.size(0), left.size(1), left.size(2), left.size(3), num_groups, max_disp};
}

// One row of the volume at disparities [d0, d0 + kDisp), for x >= d0 + kDisp - 1 (the caller does the
// first columns): the sums over channels stay in registers, kDisp disparities x kWidth columns at a
// time, so each loaded left value serves kDisp products and nothing is stored until the end.
constexpr int64_t kDisp = 4, kWidth = 16;

template <typename scalar_t, typename Cost>
DCVSM_SIMD_CLONES void volume_row_block(const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
                                        int64_t channel_stride, int64_t channels, int64_t width, int64_t d0,
                                        int64_t row_stride, scalar_t* __restrict__ out, scalar_t divisor, Cost cost) {
  int64_t x = d0 + kDisp - 1;
  for (; x + kWidth <= width; x += kWidth) {
    scalar_t acc[kDisp][kWidth] = {};
    for (int64_t c = 0; c < channels; ++c) {
      const scalar_t* l = left + c * channel_stride + x;
      const scalar_t* r = right + c * channel_stride + x - d0;
      for (int64_t j = 0; j < kWidth; ++j) {
        const scalar_t lv = l[j];
        for (int64_t k = 0; k < kDisp; ++k) acc[k][j] += cost(lv, r[j - k]);
      }
    }
    for (int64_t k = 0; k < kDisp; ++k)
      for (int64_t j = 0; j < kWidth; ++j) out[k * row_stride + x + j] = acc[k][j] / divisor;
  }
  for (; x < width; ++x) {
    for (int64_t k = 0; k < kDisp; ++k) {
      scalar_t acc = 0;
      for (int64_t c = 0; c < channels; ++c)
        acc += cost(left[c * channel_stride + x], right[c * channel_stride + x - d0 - k]);
      out[k * row_stride + x] = acc / divisor;
    }
  }
}

// cost(l, r) -> contribution of one channel; each sum is divided by `divisor`. The sums run over the
// channels in order, one rounding per product and per addition (the build turns off FMA contraction),
// and end in a division, as torch's mean does: the result is bit-identical to the reference loop in
// float32 too, which the authors' random-weight checkpoint, near top-k ties, needs.
template <typename scalar_t, typename Cost>
void shifted_volume_forward_loop(const scalar_t* left, const scalar_t* right, scalar_t* volume, const Shape& s,
                                 scalar_t divisor, Cost cost) {
  const int64_t H = s.height, W = s.width, D = s.disparities, G = s.groups, cpg = s.per_group(), plane = H * W;
  at::parallel_for(0, s.rows(), 1, [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / (G * H), g = (task / H) % G, y = task % H;
      const scalar_t* l = left + (b * s.channels + g * cpg) * plane + y * W;
      const scalar_t* r = right + (b * s.channels + g * cpg) * plane + y * W;
      scalar_t* out_row = volume + ((b * G + g) * D * H + y) * W;  // disparity d at out_row + d * plane
      // Columns a block does not cover: x < d is 0, and the first kDisp - 1 valid columns of each
      // block (or of every disparity past the last full block) are summed one by one.
      for (int64_t d = 0; d < D; ++d) {
        scalar_t* out = out_row + d * plane;
        const int64_t block_start = d - d % kDisp, full_block = block_start + kDisp <= D;
        const int64_t done_from = full_block ? block_start + kDisp - 1 : W;
        std::fill(out, out + std::min(d, W), scalar_t(0));
        for (int64_t x = d; x < std::min(done_from, W); ++x) {
          scalar_t acc = 0;
          for (int64_t c = 0; c < cpg; ++c) acc += cost(l[c * plane + x], r[c * plane + x - d]);
          out[x] = acc / divisor;
        }
      }
      for (int64_t d0 = 0; d0 + kDisp <= D; d0 += kDisp)
        volume_row_block(l, r, plane, cpg, W, d0, plane, out_row + d0 * plane, divisor, cost);
    }
  });
}

// Adds disparity d's contribution to the gradient rows of `channels` channels (g already scaled).
template <typename scalar_t, typename Grad>
DCVSM_SIMD_CLONES void volume_row_backward(const scalar_t* __restrict__ g, const scalar_t* __restrict__ left,
                                           const scalar_t* __restrict__ right, scalar_t* __restrict__ grad_left,
                                           scalar_t* __restrict__ grad_right, int64_t channel_stride,
                                           int64_t channels, int64_t width, int64_t d, Grad grad) {
  for (int64_t c = 0; c < channels; ++c) {
    const int64_t o = c * channel_stride;
    for (int64_t x = d; x < width; ++x) grad(g[x], left[o + x], right[o + x - d], grad_left[o + x], grad_right[o + x - d]);
  }
}

// grad(g, l, r, gl, gr) adds the contribution of one volume element's gradient g to gl and gr.
template <typename scalar_t, typename Grad>
void shifted_volume_backward_loop(const scalar_t* grad_volume, const scalar_t* left, const scalar_t* right,
                                  scalar_t* grad_left, scalar_t* grad_right, const Shape& s, scalar_t scale,
                                  Grad grad) {
  const int64_t H = s.height, W = s.width, D = s.disparities, G = s.groups, cpg = s.per_group(), plane = H * W;
  at::parallel_for(0, s.rows(), 1, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> scaled(W);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / (G * H), g = (task / H) % G, y = task % H;
      const int64_t offset = (b * s.channels + g * cpg) * plane + y * W;
      for (int64_t c = 0; c < cpg; ++c) {
        std::fill(grad_left + offset + c * plane, grad_left + offset + c * plane + W, scalar_t(0));
        std::fill(grad_right + offset + c * plane, grad_right + offset + c * plane + W, scalar_t(0));
      }
      for (int64_t d = 0; d < std::min(D, W); ++d) {
        const scalar_t* gv = grad_volume + (((b * G + g) * D + d) * H + y) * W;
        for (int64_t x = d; x < W; ++x) scaled[x] = gv[x] * scale;
        volume_row_backward(scaled.data(), left + offset, right + offset, grad_left + offset, grad_right + offset,
                            plane, cpg, W, d, grad);
      }
    }
  });
}

// The correlation cost (gwc and norm_correlation) and its gradient.
const auto product_cost = [](auto l, auto r) { return l * r; };
const auto product_grad = [](auto g, auto l, auto r, auto& gl, auto& gr) {
  gl += g * r;
  gr += g * l;
};

// The op around the loop: checks, contiguous inputs, a fresh output, the dtype dispatch. `cost` is a
// generic lambda (l, r) -> value; the sums over a group's channels are divided by the channel count
// where `mean` is set.
template <typename Cost>
at::Tensor shifted_volume_forward(const char* op, const at::Tensor& left_in, const at::Tensor& right_in,
                                  int64_t max_disp, int64_t num_groups, bool mean, Cost cost) {
  check_feature_pair(op, left_in, right_in, max_disp, num_groups);
  const auto left = left_in.contiguous(), right = right_in.contiguous();
  const auto s = shape_of(left, max_disp, num_groups);
  const double divisor = mean ? static_cast<double>(std::max<int64_t>(s.per_group(), 1)) : 1.0;
  auto volume = empty_output({s.batch, num_groups, max_disp, s.height, s.width}, left.options());
  AT_DISPATCH_FLOATING_TYPES(left.scalar_type(), "shifted_volume", [&] {
    shifted_volume_forward_loop<scalar_t>(left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(),
                                          volume.mutable_data_ptr<scalar_t>(), s, static_cast<scalar_t>(divisor), cost);
  });
  return volume;
}

// `grad` is a generic lambda (g, l, r, gl&, gr&) that adds one element's contribution, g already scaled
// as in the forward.
template <typename Grad>
std::tuple<at::Tensor, at::Tensor> shifted_volume_backward(const char* op, const at::Tensor& grad_in,
                                                           const at::Tensor& left_in, const at::Tensor& right_in,
                                                           int64_t max_disp, int64_t num_groups, bool mean,
                                                           double factor, Grad grad) {
  check_feature_pair(op, left_in, right_in, max_disp, num_groups);
  check_volume_grad(op, grad_in, left_in, num_groups, max_disp);
  const auto grad_volume = grad_in.contiguous(), left = left_in.contiguous(), right = right_in.contiguous();
  const auto s = shape_of(left, max_disp, num_groups);
  const double scale = mean && s.per_group() > 0 ? factor / s.per_group() : factor;
  auto grad_left = at::empty_like(left), grad_right = at::empty_like(right);
  AT_DISPATCH_FLOATING_TYPES(left.scalar_type(), "shifted_volume", [&] {
    shifted_volume_backward_loop<scalar_t>(grad_volume.const_data_ptr<scalar_t>(), left.const_data_ptr<scalar_t>(),
                                           right.const_data_ptr<scalar_t>(), grad_left.mutable_data_ptr<scalar_t>(),
                                           grad_right.mutable_data_ptr<scalar_t>(), s, static_cast<scalar_t>(scale),
                                           grad);
  });
  return {grad_left, grad_right};
}

}  // namespace cpu
}  // namespace dcvsm_ext

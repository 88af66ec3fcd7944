// The loop shared by the correlation-like volumes on the CPU (gwc, gwc_subtract, norm_correlation):
//   volume[b, g, d, y, x] = scale * sum over the channels c of group g of cost(left[b, c, y, x], right[b, c, y, x - d])
// for x >= d, and 0 for x < d. The forward takes two layouts (gwc and gwc_subtract; norm_correlation
// makes its normalised inputs contiguous and always takes the first):
//   NCHW inputs -> a contiguous NCDHW volume; one task per (batch, group, row) reads the rows in place.
//   NHWC inputs -> a channels_last_3d volume ([B][D][H][W][G] in memory), no layout copies on either
//     side; one task per (batch, row) first transposes that row of both inputs into [c][x][g] buffers.
// Either way a task sees `cpg` channel planes of row elements, where disparity d pairs element e of left
// with element e - d * step of right (step 1 for NCHW rows, G for the [x][g] elements of a buffer row)
// and writes whole rows of the volume, so no two tasks write the same element. The backward runs on
// NCHW (it makes its inputs contiguous). The inner loops run over row elements and vectorise.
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

// A row of `channels` planes (channel_stride apart) of `width` elements each; see the top of the file.
template <typename scalar_t>
struct Rows {
  const scalar_t* left;
  const scalar_t* right;
  int64_t channel_stride, channels, width, step;
};

// One row of the volume at disparities [d0, d0 + kDisp), for elements e >= (d0 + kDisp - 1) * step (the
// caller does the first ones): the sums over channels stay in registers, kDisp disparities x kWidth
// elements at a time, so each loaded left value serves kDisp products and nothing is stored until the end.
constexpr int64_t kDisp = 4, kWidth = 16;

template <typename scalar_t, typename Cost>
DCVSM_SIMD_CLONES void volume_row_block(Rows<scalar_t> rows, int64_t d0, int64_t disp_stride,
                                        scalar_t* __restrict__ out, scalar_t divisor, Cost cost) {
  const scalar_t* __restrict__ left = rows.left;
  const scalar_t* __restrict__ right = rows.right;
  const int64_t cs = rows.channel_stride, width = rows.width, step = rows.step;
  int64_t e = (d0 + kDisp - 1) * step;
  for (; e + kWidth <= width; e += kWidth) {
    scalar_t acc[kDisp][kWidth] = {};
    for (int64_t c = 0; c < rows.channels; ++c) {
      const scalar_t* l = left + c * cs + e;
      const scalar_t* r = right + c * cs + e - d0 * step;
      for (int64_t j = 0; j < kWidth; ++j) {
        const scalar_t lv = l[j];
        for (int64_t k = 0; k < kDisp; ++k) acc[k][j] += cost(lv, r[j - k * step]);
      }
    }
    for (int64_t k = 0; k < kDisp; ++k)
      for (int64_t j = 0; j < kWidth; ++j) out[k * disp_stride + e + j] = acc[k][j] / divisor;
  }
  for (; e < width; ++e) {
    for (int64_t k = 0; k < kDisp; ++k) {
      scalar_t acc = 0;
      for (int64_t c = 0; c < rows.channels; ++c)
        acc += cost(left[c * cs + e], right[c * cs + e - (d0 + k) * step]);
      out[k * disp_stride + e] = acc / divisor;
    }
  }
}

// cost(l, r) -> contribution of one channel; each sum is divided by `divisor`. The sums run over the
// channels in order, one rounding per product and per addition (the build turns off FMA contraction),
// and end in a division, as torch's mean does. In float32 most elements equal the reference loop's bit
// for bit; where torch's mean sums a slice's tail in another order (its vectorised reduction), some
// differ by an ulp or so (under 2 % at C = 320, 20 groups, W = 312), no further from float64 than the
// reference. Both layouts go through here, so they give the same bits. Disparity d's row is
// out_row + d * disp_stride.
template <typename scalar_t, typename Cost>
void volume_rows(Rows<scalar_t> rows, int64_t disparities, scalar_t* out_row, int64_t disp_stride, scalar_t divisor,
                 Cost cost) {
  const int64_t cs = rows.channel_stride, width = rows.width, step = rows.step;
  // Elements a block does not cover: e < d * step is 0, and the first (kDisp - 1) * step valid elements
  // of each block (or all of every disparity past the last full block) are summed one by one.
  for (int64_t d = 0; d < disparities; ++d) {
    scalar_t* out = out_row + d * disp_stride;
    const int64_t block_start = d - d % kDisp, full_block = block_start + kDisp <= disparities;
    const int64_t first = std::min(d * step, width), done_from = full_block ? (block_start + kDisp - 1) * step : width;
    std::fill(out, out + first, scalar_t(0));
    for (int64_t e = first; e < std::min(done_from, width); ++e) {
      scalar_t acc = 0;
      for (int64_t c = 0; c < rows.channels; ++c) acc += cost(rows.left[c * cs + e], rows.right[c * cs + e - d * step]);
      out[e] = acc / divisor;
    }
  }
  for (int64_t d0 = 0; d0 + kDisp <= disparities; d0 += kDisp)
    volume_row_block(rows, d0, disp_stride, out_row + d0 * disp_stride, divisor, cost);
}

// NCHW inputs (contiguous) -> a contiguous [B, G, D, H, W] volume.
template <typename scalar_t, typename Cost>
void shifted_volume_forward_loop(const scalar_t* left, const scalar_t* right, scalar_t* volume, const Shape& s,
                                 scalar_t divisor, Cost cost) {
  const int64_t H = s.height, W = s.width, D = s.disparities, G = s.groups, cpg = s.per_group(), plane = H * W;
  at::parallel_for(0, s.rows(), 1, [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / (G * H), g = (task / H) % G, y = task % H;
      const int64_t offset = (b * s.channels + g * cpg) * plane + y * W;
      volume_rows(Rows<scalar_t>{left + offset, right + offset, plane, cpg, W, 1}, D,
                  volume + ((b * G + g) * D * H + y) * W, plane, divisor, cost);
    }
  });
}

// out[(c * W + x) * G + g] = row[x * x_stride + (g * cpg + c) * c_stride]: one row of an NHWC feature map
// (any strides) regrouped so that each channel index within a group is one plane of [x][g] elements,
// which the volume's innermost [x][g] order then reads contiguously at every disparity. The inner loop
// is a strided gather that GCC leaves scalar unless told (omp simd): this copy is a fifth of the op.
template <typename scalar_t>
DCVSM_SIMD_CLONES void group_planes_of_row(const scalar_t* __restrict__ row, int64_t c_stride, int64_t x_stride,
                                           int64_t width, int64_t groups, int64_t cpg, scalar_t* __restrict__ out) {
  for (int64_t x = 0; x < width; ++x)
    for (int64_t c = 0; c < cpg; ++c)
#pragma omp simd
      for (int64_t g = 0; g < groups; ++g)
        out[(c * width + x) * groups + g] = row[x * x_stride + (g * cpg + c) * c_stride];
}

// NHWC inputs (any strides) -> `volume`, a channels_last_3d [B, G, D, H, W] tensor.
template <typename scalar_t, typename Cost>
void shifted_volume_forward_nhwc(const at::Tensor& left, const at::Tensor& right, scalar_t* volume, const Shape& s,
                                 scalar_t divisor, Cost cost) {
  const int64_t H = s.height, W = s.width, D = s.disparities, G = s.groups, C = s.channels, cpg = s.per_group();
  const auto regroup = [&](const at::Tensor& t, int64_t b, int64_t y, scalar_t* out) {
    group_planes_of_row(t.const_data_ptr<scalar_t>() + b * t.stride(0) + y * t.stride(2), t.stride(1), t.stride(3), W,
                        G, cpg, out);
  };
  at::parallel_for(0, s.batch * H, 1, [&](int64_t begin, int64_t end) {
    std::vector<scalar_t> buffers(2 * C * W);  // this row of left, then of right, as [c][x][g]
    scalar_t* lt = buffers.data();
    scalar_t* rt = lt + C * W;
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / H, y = task % H;
      regroup(left, b, y, lt);
      regroup(right, b, y, rt);
      // Volume (b, g, d, y, x) lies at ((b * D + d) * H + y) * W * G + x * G + g.
      volume_rows(Rows<scalar_t>{lt, rt, W * G, cpg, W * G, G}, D, volume + (b * D * H + y) * W * G, H * W * G,
                  divisor, cost);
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

// Whether the forward computes straight from NHWC: both inputs channels-last in memory. For C = 1 or
// H = W = 1 the two layouts are one and the same memory, and NCHW (the contiguous volume) is kept.
inline bool channels_last_pair(const at::Tensor& left, const at::Tensor& right) {
  return left.size(1) > 1 && left.size(2) * left.size(3) > 1 &&
         left.suggest_memory_format() == at::MemoryFormat::ChannelsLast &&
         right.suggest_memory_format() == at::MemoryFormat::ChannelsLast;
}

// The op around the loops: checks, the layout, a fresh output, the dtype dispatch. `cost` is a generic
// lambda (l, r) -> value; the sums over a group's channels are divided by the channel count where `mean`
// is set. Channels-last inputs give a channels_last_3d volume (same values), others a contiguous one.
template <typename Cost>
at::Tensor shifted_volume_forward(const char* op, const at::Tensor& left_in, const at::Tensor& right_in,
                                  int64_t max_disp, int64_t num_groups, bool mean, Cost cost) {
  check_feature_pair(op, left_in, right_in, max_disp, num_groups);
  const auto s = shape_of(left_in, max_disp, num_groups);
  const double divisor = mean ? static_cast<double>(std::max<int64_t>(s.per_group(), 1)) : 1.0;
  const bool nhwc = channels_last_pair(left_in, right_in);
  const auto left = nhwc ? left_in : left_in.contiguous(), right = nhwc ? right_in : right_in.contiguous();
  auto volume = empty_output({s.batch, num_groups, max_disp, s.height, s.width},
                             left.options().memory_format(nhwc ? at::MemoryFormat::ChannelsLast3d
                                                               : at::MemoryFormat::Contiguous));
  AT_DISPATCH_FLOATING_TYPES(left.scalar_type(), "shifted_volume", [&] {
    const auto div = static_cast<scalar_t>(divisor);
    if (nhwc)
      shifted_volume_forward_nhwc<scalar_t>(left, right, volume.mutable_data_ptr<scalar_t>(), s, div, cost);
    else
      shifted_volume_forward_loop<scalar_t>(left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(),
                                            volume.mutable_data_ptr<scalar_t>(), s, div, cost);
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

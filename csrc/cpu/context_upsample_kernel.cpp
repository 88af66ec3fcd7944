// Context (superpixel) upsampling on the CPU: out[b, Y, X] = sum over the 3x3 neighbours k of the
// quarter-resolution parent (Y/4, X/4) of weights[b, k, Y, X] * disparity[b, 0, Y/4 + dy_k, X/4 + dx_k],
// zero outside the image; k = 3 (dy + 1) + (dx + 1), the order of F.unfold.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <vector>

#include "../checks.h"
#include "cpu_utils.h"

namespace dcvsm_ext {
namespace {

// row[X] += weights[X] * neighbours[X / 4] over one full-resolution row (4 columns per parent).
template <typename scalar_t>
DCVSM_SIMD_CLONES void accumulate_row(const scalar_t* __restrict__ weights, const scalar_t* __restrict__ neighbours,
                                      scalar_t* __restrict__ row, int64_t parents) {
  for (int64_t x = 0; x < parents; ++x)
    for (int64_t t = 0; t < 4; ++t) row[4 * x + t] += weights[4 * x + t] * neighbours[x];
}

// Copies disparity row yy (zero outside [0, h)) into padded[1 .. w], with zeros at both ends.
template <typename scalar_t>
void padded_row(const scalar_t* disparity, int64_t h, int64_t w, int64_t yy, scalar_t* padded) {
  std::fill(padded, padded + w + 2, scalar_t(0));
  if (yy >= 0 && yy < h) std::copy(disparity + yy * w, disparity + (yy + 1) * w, padded + 1);
}

at::Tensor context_upsample(const at::Tensor& disparity_in, const at::Tensor& weights_in) {
  check_upsample("context_upsample", disparity_in, weights_in);
  const auto disparity = disparity_in.contiguous(), weights = weights_in.contiguous();
  const int64_t B = disparity.size(0), h = disparity.size(2), w = disparity.size(3), Hu = 4 * h, Wu = 4 * w;
  auto out = cpu::empty_output({B, Hu, Wu}, disparity.options());
  AT_DISPATCH_FLOATING_TYPES(disparity.scalar_type(), "context_upsample", [&] {
    const scalar_t* disp = disparity.const_data_ptr<scalar_t>();
    const scalar_t* wt = weights.const_data_ptr<scalar_t>();
    scalar_t* o = out.mutable_data_ptr<scalar_t>();
    at::parallel_for(0, B * Hu, 1, [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> padded(w + 2);
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / Hu, Y = task % Hu;
        scalar_t* __restrict__ row = o + task * Wu;
        std::fill(row, row + Wu, scalar_t(0));
        for (int64_t k = 0; k < 9; ++k) {
          const int64_t dy = k / 3 - 1, dx = k % 3 - 1;
          padded_row(disp + b * h * w, h, w, Y / 4 + dy, padded.data());
          accumulate_row(wt + ((b * 9 + k) * Hu + Y) * Wu, padded.data() + 1 + dx, row, w);
        }
      }
    });
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> context_upsample_backward(const at::Tensor& grad_in, const at::Tensor& disparity_in,
                                                             const at::Tensor& weights_in) {
  check_upsample("context_upsample_backward", disparity_in, weights_in);
  check_floating("context_upsample_backward", "grad_upsampled", grad_in, 3);
  const int64_t B = disparity_in.size(0), h = disparity_in.size(2), w = disparity_in.size(3), Hu = 4 * h, Wu = 4 * w;
  TORCH_CHECK_VALUE(grad_in.sizes() == at::IntArrayRef({B, Hu, Wu}), "context_upsample_backward: grad_upsampled ",
                    "must be [B, 4h, 4w], got ", grad_in.sizes());
  check_same_device_dtype("context_upsample_backward", grad_in, disparity_in);
  const auto grad = grad_in.contiguous(), disparity = disparity_in.contiguous(), weights = weights_in.contiguous();
  auto grad_disparity = at::empty_like(disparity);
  auto grad_weights = cpu::empty_output(weights.sizes(), weights.options());
  AT_DISPATCH_FLOATING_TYPES(disparity.scalar_type(), "context_upsample_backward", [&] {
    const scalar_t* g = grad.const_data_ptr<scalar_t>();
    const scalar_t* disp = disparity.const_data_ptr<scalar_t>();
    const scalar_t* wt = weights.const_data_ptr<scalar_t>();
    scalar_t* gw = grad_weights.mutable_data_ptr<scalar_t>();
    scalar_t* gd = grad_disparity.mutable_data_ptr<scalar_t>();
    // grad_weights[b, k, Y, X] = grad[b, Y, X] * neighbour k: one task per (batch, full-resolution row).
    at::parallel_for(0, B * Hu, 1, [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> padded(w + 2);
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / Hu, Y = task % Hu;
        const scalar_t* __restrict__ grow = g + task * Wu;
        for (int64_t k = 0; k < 9; ++k) {
          const int64_t dy = k / 3 - 1, dx = k % 3 - 1;
          padded_row(disp + b * h * w, h, w, Y / 4 + dy, padded.data());
          const scalar_t* __restrict__ p = padded.data() + 1 + dx;
          scalar_t* __restrict__ gwk = gw + ((b * 9 + k) * Hu + Y) * Wu;
          for (int64_t X = 0; X < Wu; ++X) gwk[X] = grow[X] * p[X / 4];
        }
      }
    });
    // grad_disparity[b, 0, y, x] gathers grad * weight over the 4x4 children of every parent that sees
    // (y, x) as its neighbour k, i.e. the parent (y - dy, x - dx): one task per (batch, quarter row).
    at::parallel_for(0, B * h, 1, [&](int64_t begin, int64_t end) {
      std::vector<scalar_t> children(w);
      for (int64_t task = begin; task < end; ++task) {
        const int64_t b = task / h, y = task % h;
        scalar_t* __restrict__ out = gd + task * w;
        std::fill(out, out + w, scalar_t(0));
        for (int64_t k = 0; k < 9; ++k) {
          const int64_t dy = k / 3 - 1, dx = k % 3 - 1, parent_y = y - dy;
          if (parent_y < 0 || parent_y >= h) continue;
          std::fill(children.begin(), children.end(), scalar_t(0));
          for (int64_t s = 0; s < 4; ++s) {
            const int64_t Y = 4 * parent_y + s;
            const scalar_t* __restrict__ grow = g + (b * Hu + Y) * Wu;
            const scalar_t* __restrict__ wk = wt + ((b * 9 + k) * Hu + Y) * Wu;
            for (int64_t X = 0; X < Wu; ++X) children[X / 4] += grow[X] * wk[X];
          }
          // Parent column x - dx feeds column x.
          for (int64_t x = std::max<int64_t>(dx, 0); x < std::min(w, w + dx); ++x) out[x] += children[x - dx];
        }
      }
    });
  });
  return {grad_disparity, grad_weights};
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) {
  m.impl("context_upsample", &context_upsample);
  m.impl("context_upsample_backward", &context_upsample_backward);
}

}  // namespace dcvsm_ext

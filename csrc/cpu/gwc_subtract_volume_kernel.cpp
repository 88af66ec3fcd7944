// Group-wise subtraction volume on the CPU: the sum over each group's channels of (left - shifted right)^2.
#include <torch/library.h>

#include "shifted_volume.h"

namespace dcvsm_ext {
namespace {

at::Tensor gwc_subtract_volume(const at::Tensor& left, const at::Tensor& right, int64_t max_disp,
                               int64_t num_groups) {
  return cpu::shifted_volume_forward("gwc_subtract_volume", left, right, max_disp, num_groups, /*mean=*/false,
                                     [](auto l, auto r) { return (l - r) * (l - r); });
}

// d/dl (l - r)^2 = 2 (l - r) = -d/dr (l - r)^2: the factor 2 is the scale.
std::tuple<at::Tensor, at::Tensor> gwc_subtract_volume_backward(const at::Tensor& grad, const at::Tensor& left,
                                                                const at::Tensor& right, int64_t max_disp,
                                                                int64_t num_groups) {
  return cpu::shifted_volume_backward("gwc_subtract_volume_backward", grad, left, right, max_disp, num_groups, /*mean=*/false, 2.0,
                                      [](auto g, auto l, auto r, auto& gl, auto& gr) {
                                        const auto t = g * (l - r);
                                        gl += t;
                                        gr -= t;
                                      });
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) {
  m.impl("gwc_subtract_volume", &gwc_subtract_volume);
  m.impl("gwc_subtract_volume_backward", &gwc_subtract_volume_backward);
}

}  // namespace dcvsm_ext

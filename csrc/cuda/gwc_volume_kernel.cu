// Group-wise correlation volume on the GPU: the mean over each group's channels of left * shifted right.
#include <torch/library.h>

#include "shifted_volume.cuh"

namespace dcvsm_ext {
namespace {

at::Tensor gwc_volume(const at::Tensor& left, const at::Tensor& right, int64_t max_disp, int64_t num_groups) {
  return cuda::shifted_volume_forward("gwc_volume", left, right, max_disp, num_groups, /*mean=*/true, 1.0,
                                      cuda::ProductCost{});
}

std::tuple<at::Tensor, at::Tensor> gwc_volume_backward(const at::Tensor& grad, const at::Tensor& left,
                                                       const at::Tensor& right, int64_t max_disp, int64_t num_groups) {
  return cuda::shifted_volume_backward("gwc_volume_backward", grad, left, right, max_disp, num_groups,
                                       /*mean=*/true, 1.0, cuda::ProductCost{});
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) {
  m.impl("gwc_volume", &gwc_volume);
  m.impl("gwc_volume_backward", &gwc_volume_backward);
}

}  // namespace dcvsm_ext

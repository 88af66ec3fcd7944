// Group-wise subtraction volume on the GPU: the sum over each group's channels of (left - shifted right)^2.
#include <torch/library.h>

#include "shifted_volume.cuh"

namespace dcvsm_ext {
namespace {

// d/dl (l - r)^2 = 2 (l - r) = -d/dr (l - r)^2: the factor 2 is the backward's scale.
struct SquaredDifferenceCost {
  template <typename T>
  __device__ T operator()(T l, T r) const { return (l - r) * (l - r); }
  template <typename T>
  __device__ T dleft(T g, T l, T r) const { return g * (l - r); }
  template <typename T>
  __device__ T dright(T g, T l, T r) const { return g * (r - l); }
};

at::Tensor gwc_subtract_volume(const at::Tensor& left, const at::Tensor& right, int64_t max_disp,
                               int64_t num_groups) {
  return cuda::shifted_volume_forward("gwc_subtract_volume", left, right, max_disp, num_groups, /*mean=*/false,
                                      1.0, SquaredDifferenceCost{});
}

std::tuple<at::Tensor, at::Tensor> gwc_subtract_volume_backward(const at::Tensor& grad, const at::Tensor& left,
                                                                const at::Tensor& right, int64_t max_disp,
                                                                int64_t num_groups) {
  return cuda::shifted_volume_backward("gwc_subtract_volume_backward", grad, left, right, max_disp, num_groups,
                                       /*mean=*/false, 2.0, SquaredDifferenceCost{});
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) {
  m.impl("gwc_subtract_volume", &gwc_subtract_volume);
  m.impl("gwc_subtract_volume_backward", &gwc_subtract_volume_backward);
}

}  // namespace dcvsm_ext

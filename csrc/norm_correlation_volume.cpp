// Schemas of norm_correlation_volume and its backward; kernels in cpu/norm_correlation_volume_kernel.cpp and cuda/norm_correlation_volume_kernel.cu.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("norm_correlation_volume(Tensor left, Tensor right, int max_disp) -> Tensor");
  m.def("norm_correlation_volume_backward(Tensor grad_volume, Tensor left, Tensor right, int max_disp) -> (Tensor, Tensor)");
}

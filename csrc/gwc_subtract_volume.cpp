// Schemas of gwc_subtract_volume and its backward; kernels in cpu/gwc_subtract_volume_kernel.cpp and cuda/gwc_subtract_volume_kernel.cu.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("gwc_subtract_volume(Tensor left, Tensor right, int max_disp, int num_groups) -> Tensor");
  m.def("gwc_subtract_volume_backward(Tensor grad_volume, Tensor left, Tensor right, int max_disp, int num_groups) -> (Tensor, Tensor)");
}

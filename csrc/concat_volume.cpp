// Schemas of concat_volume and its backward; kernels in cpu/concat_volume_kernel.cpp and cuda/concat_volume_kernel.cu.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("concat_volume(Tensor left, Tensor right, int max_disp) -> Tensor");
  m.def("concat_volume_backward(Tensor grad_volume) -> (Tensor, Tensor)");
}

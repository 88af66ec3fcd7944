// Schemas of context_upsample and its backward; kernels in cpu/context_upsample_kernel.cpp and cuda/context_upsample_kernel.cu.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("context_upsample(Tensor disparity, Tensor weights) -> Tensor");
  m.def("context_upsample_backward(Tensor grad_upsampled, Tensor disparity, Tensor weights) -> (Tensor, Tensor)");
}

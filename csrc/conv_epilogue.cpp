// Schema of conv_epilogue; kernels in cpu/conv_epilogue_kernel.cpp and cuda/conv_epilogue_kernel.cu.
// Its backward is made of torch ops (dcvsm_ext/_registrations.py): an element-wise mask and a sum.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("conv_epilogue(Tensor x, Tensor bias, Tensor? residual, float? negative_slope) -> Tensor");
}

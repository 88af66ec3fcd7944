// Schema of conv3x3_winograd; its kernels are in cpu/conv3x3_winograd_kernel.cpp and
// cuda/conv3x3_winograd_kernel.cu (the algorithm: winograd.h). Its backward is made of torch ops
// (dcvsm_ext/_registrations.py).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("conv3x3_winograd(Tensor x, Tensor weight, Tensor bias, Tensor? residual, float? negative_slope, "
        "int dilation) -> Tensor");
}

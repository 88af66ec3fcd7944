// Schema of conv3x3_winograd; its kernel is in cpu/conv3x3_winograd_kernel.cpp (CPU only: on CUDA,
// cuDNN picks its own algorithms). Its backward is made of torch ops (dcvsm_ext/_registrations.py).
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("conv3x3_winograd(Tensor x, Tensor weight, Tensor bias, Tensor? residual, float? negative_slope, "
        "int dilation) -> Tensor");
}

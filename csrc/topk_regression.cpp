// Schemas of topk_regression and its backward; kernels in cpu/topk_regression_kernel.cpp and cuda/topk_regression_kernel.cu.
#include <torch/library.h>

TORCH_LIBRARY_FRAGMENT(dcvsm_ext, m) {
  m.def("topk_regression(Tensor cost, int k) -> (Tensor disparity, Tensor indices, Tensor probs)");
  m.def("topk_regression_backward(Tensor grad_disparity, Tensor indices, Tensor probs, int max_disp) -> Tensor");
}

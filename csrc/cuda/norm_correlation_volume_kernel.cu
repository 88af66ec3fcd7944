// Norm correlation volume on the GPU. Each feature vector is divided by its L2 norm plus 1e-5 once
// (one launch for both images); the volume is then the mean over channels of the product of the
// normalised vectors, the gwc kernel with one group. The backward recomputes the normalisation, runs
// the gwc backward on the normalised features and goes back through the normalisation in the
// cancellation-free form of cpu/norm_correlation_volume_kernel.cpp.
#include <torch/library.h>

#include "shifted_volume.cuh"

namespace dcvsm_ext {
namespace {

using cuda::ceil_div;
using cuda::current_stream;

constexpr double kEps = 1e-5;
constexpr int kThreads = 256;

// One image's tensors. Both images go in one launch, blockIdx.y picking left (0) or right (1); the
// norms are kept in the accumulation type.
template <typename scalar_t>
struct Side {
  using acc_t = at::opmath_type<scalar_t>;
  const scalar_t* features;
  const acc_t* norms_in;            // normalize_backward
  const scalar_t* grad_normalized;  // normalize_backward
  scalar_t* out;                    // the normalised features, or the features' gradient
  acc_t* norms_out;                 // normalize
};

// One thread per pixel: norm = ||f||_2 over the channels, normalized = f / (norm + eps).
template <typename scalar_t>
__global__ void normalize_kernel(Side<scalar_t> left, Side<scalar_t> right, int64_t pixels, int channels,
                                 int64_t plane) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (i >= pixels) return;
  const Side<scalar_t> side = blockIdx.y == 0 ? left : right;
  const int64_t offset = (i / plane) * channels * plane + i % plane;  // channel c at + c * plane
  const scalar_t* f = side.features + offset;
  acc_t squares = 0;
  for (int c = 0; c < channels; ++c) {
    const acc_t v = static_cast<acc_t>(f[c * plane]);
    squares += v * v;
  }
  const acc_t norm = cuda::sqrt_acc(squares), den = norm + acc_t(kEps);
  side.norms_out[i] = norm;
  scalar_t* out = side.out + offset;
  for (int c = 0; c < channels; ++c) out[c * plane] = static_cast<scalar_t>(static_cast<acc_t>(f[c * plane]) / den);
}

// The gradient through f / (||f|| + eps), given the gradient g of the normalised features. With
// n = ||f||, u = f / n, den = n + eps and t = <g, u>:
//   grad_f = g / den - f <g, f> / (n den^2) = ((g - u t) + u t eps / den) / den,
// the second form free of the cancellation the first suffers where den >> eps. u is f / n by
// division, not times a reciprocal: for C = 1 it is then exactly +-1 and g - u t exactly 0 (as in
// cpu/norm_correlation_volume_kernel.cpp). Where n = 0 the u terms vanish. One thread per pixel.
template <typename scalar_t>
__global__ void normalize_backward_kernel(Side<scalar_t> left, Side<scalar_t> right, int64_t pixels, int channels,
                                          int64_t plane) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (i >= pixels) return;
  const Side<scalar_t> side = blockIdx.y == 0 ? left : right;
  const int64_t offset = (i / plane) * channels * plane + i % plane;
  const scalar_t* f = side.features + offset;
  const scalar_t* g = side.grad_normalized + offset;
  const acc_t norm = side.norms_in[i], den = norm + acc_t(kEps);
  const auto unit = [norm](acc_t v) { return norm > acc_t(0) ? v / norm : acc_t(0); };
  acc_t t = 0;
  for (int c = 0; c < channels; ++c) t += static_cast<acc_t>(g[c * plane]) * unit(static_cast<acc_t>(f[c * plane]));
  scalar_t* out = side.out + offset;
  for (int c = 0; c < channels; ++c) {
    const acc_t ut = unit(static_cast<acc_t>(f[c * plane])) * t;
    out[c * plane] = static_cast<scalar_t>(((static_cast<acc_t>(g[c * plane]) - ut) + ut * acc_t(kEps) / den) / den);
  }
}

// Returns (left / (||left|| + eps), right / (||right|| + eps), ||left||, ||right||) for contiguous
// CUDA features of one shape; the norms are [B, 1, H, W] in the accumulation type.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> normalize(const at::Tensor& left, const at::Tensor& right) {
  const int64_t B = left.size(0), H = left.size(2), W = left.size(3), pixels = B * H * W;
  const auto norm_options = left.options().dtype(at::toOpMathType(left.scalar_type()));
  auto left_n = at::empty_like(left), right_n = at::empty_like(right);
  auto left_norm = at::empty({B, 1, H, W}, norm_options), right_norm = at::empty({B, 1, H, W}, norm_options);
  if (left.numel() == 0) return {left_n, right_n, left_norm.zero_(), right_norm.zero_()};
  DCVSM_DISPATCH_FLOATING_TYPES(left.scalar_type(), "normalize", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    Side<scalar_t> l{}, r{};
    l.features = left.const_data_ptr<scalar_t>();
    r.features = right.const_data_ptr<scalar_t>();
    l.out = left_n.mutable_data_ptr<scalar_t>();
    r.out = right_n.mutable_data_ptr<scalar_t>();
    l.norms_out = left_norm.mutable_data_ptr<acc_t>();
    r.norms_out = right_norm.mutable_data_ptr<acc_t>();
    const dim3 grid(cuda::grid_size("normalize", ceil_div(pixels, kThreads)), 2);
    normalize_kernel<scalar_t><<<grid, kThreads, 0, current_stream()>>>(l, r, pixels, left.size(1), H * W);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {left_n, right_n, left_norm, right_norm};
}

std::tuple<at::Tensor, at::Tensor> normalize_backward(const at::Tensor& grad_left_n, const at::Tensor& grad_right_n,
                                                      const at::Tensor& left, const at::Tensor& right,
                                                      const at::Tensor& left_norm, const at::Tensor& right_norm) {
  const int64_t B = left.size(0), H = left.size(2), W = left.size(3), pixels = B * H * W;
  auto grad_left = at::empty_like(left), grad_right = at::empty_like(right);
  if (left.numel() == 0) return {grad_left, grad_right};
  DCVSM_DISPATCH_FLOATING_TYPES(left.scalar_type(), "normalize_backward", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    Side<scalar_t> l{}, r{};
    l.features = left.const_data_ptr<scalar_t>();
    r.features = right.const_data_ptr<scalar_t>();
    l.norms_in = left_norm.const_data_ptr<acc_t>();
    r.norms_in = right_norm.const_data_ptr<acc_t>();
    l.grad_normalized = grad_left_n.const_data_ptr<scalar_t>();
    r.grad_normalized = grad_right_n.const_data_ptr<scalar_t>();
    l.out = grad_left.mutable_data_ptr<scalar_t>();
    r.out = grad_right.mutable_data_ptr<scalar_t>();
    const dim3 grid(cuda::grid_size("normalize_backward", ceil_div(pixels, kThreads)), 2);
    normalize_backward_kernel<scalar_t><<<grid, kThreads, 0, current_stream()>>>(l, r, pixels, left.size(1), H * W);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_left, grad_right};
}

at::Tensor norm_correlation_volume(const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp) {
  const char* op = "norm_correlation_volume";
  check_feature_pair(op, left_in, right_in, max_disp, 1);
  cuda::check_cuda(op, "left", left_in);
  const c10::cuda::CUDAGuard guard(left_in.device());
  const auto [left_n, right_n, left_norm, right_norm] = normalize(left_in.contiguous(), right_in.contiguous());
  return cuda::shifted_volume_forward(op, left_n, right_n, max_disp, 1, /*mean=*/true, 1.0, cuda::ProductCost{});
}

std::tuple<at::Tensor, at::Tensor> norm_correlation_volume_backward(const at::Tensor& grad, const at::Tensor& left_in,
                                                                    const at::Tensor& right_in, int64_t max_disp) {
  const char* op = "norm_correlation_volume_backward";
  check_feature_pair(op, left_in, right_in, max_disp, 1);
  cuda::check_cuda(op, "left", left_in);
  const c10::cuda::CUDAGuard guard(left_in.device());
  const auto left = left_in.contiguous(), right = right_in.contiguous();
  const auto [left_n, right_n, left_norm, right_norm] = normalize(left, right);
  const auto [grad_left_n, grad_right_n] =
      cuda::shifted_volume_backward(op, grad, left_n, right_n, max_disp, 1, /*mean=*/true, 1.0, cuda::ProductCost{});
  return normalize_backward(grad_left_n, grad_right_n, left, right, left_norm, right_norm);
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) {
  m.impl("norm_correlation_volume", &norm_correlation_volume);
  m.impl("norm_correlation_volume_backward", &norm_correlation_volume_backward);
}

}  // namespace dcvsm_ext

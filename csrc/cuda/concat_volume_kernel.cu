// Concatenation volume on the GPU: channels [0, C) hold the left features at every disparity and every
// x; channels [C, 2C) hold the right features shifted by d, 0 where x < d. Both directions are copies
// and sums, bound by the volume's bytes: one block per output plane in the forward, one thread per
// gradient element (summing its D volume elements in order) in the backward.
#include <torch/library.h>

#include "../checks.h"
#include "cuda_utils.cuh"

namespace dcvsm_ext {
namespace {

using cuda::ceil_div;
using cuda::current_stream;

constexpr int kThreads = 256;

// Block p writes volume plane p = (b * 2C + channel) * D + d, 4 columns a thread where the rows allow.
template <typename scalar_t>
__global__ void concat_forward_kernel(const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
                                      scalar_t* __restrict__ volume, int channels, int disparities, int height,
                                      int width) {
  const int64_t plane_index = blockIdx.x, bc = plane_index / disparities;
  const int d = plane_index % disparities, channel = bc % (2 * channels);
  const int64_t b = bc / (2 * channels), plane = int64_t(height) * width;
  const bool is_left = channel < channels;
  const scalar_t* src = is_left ? left + (b * channels + channel) * plane
                                : right + (b * channels + channel - channels) * plane;
  const int shift = is_left ? 0 : d;
  scalar_t* out = volume + plane_index * plane;
  if (width % 4 == 0) {
    const int groups = width / 4;
    for (int i = threadIdx.x; i < height * groups; i += blockDim.x) {
      const int y = i / groups, x = (i - y * groups) * 4;
      cuda::Vec4<scalar_t> v;
#pragma unroll
      for (int j = 0; j < 4; ++j) v.v[j] = x + j >= shift ? src[y * width + x + j - shift] : scalar_t(0);
      cuda::store4(out + y * width + x, v);
    }
  } else {
    for (int i = threadIdx.x; i < height * width; i += blockDim.x) {
      const int x = i % width;
      out[i] = x >= shift ? src[i - shift] : scalar_t(0);
    }
  }
}

// Thread (bc, p): the sum over d of grad[b, channel, d, p] (left channels), or of
// grad[b, channel, d, y, x + d] over x + d < W (right channels), in order.
template <typename scalar_t>
__global__ void concat_backward_kernel(const scalar_t* __restrict__ grad, scalar_t* __restrict__ grad_left,
                                       scalar_t* __restrict__ grad_right, int channels, int disparities, int height,
                                       int width, int pixel_blocks) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t bc = blockIdx.x / pixel_blocks;
  const int p = (blockIdx.x % pixel_blocks) * blockDim.x + threadIdx.x, plane = height * width;
  if (p >= plane) return;
  const int channel = bc % (2 * channels);
  const int64_t b = bc / (2 * channels);
  const scalar_t* g = grad + bc * disparities * int64_t(plane) + p;
  acc_t sum = 0;
  if (channel < channels) {
#pragma unroll 8
    for (int d = 0; d < disparities; ++d) sum += static_cast<acc_t>(g[d * int64_t(plane)]);
    grad_left[(b * channels + channel) * plane + p] = static_cast<scalar_t>(sum);
  } else {
    const int n = min(disparities, width - p % width);
#pragma unroll 8
    for (int d = 0; d < n; ++d) sum += static_cast<acc_t>(g[d * int64_t(plane) + d]);
    grad_right[(b * channels + channel - channels) * plane + p] = static_cast<scalar_t>(sum);
  }
}

at::Tensor concat_volume(const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp) {
  const char* op = "concat_volume";
  check_feature_pair(op, left_in, right_in, max_disp, 1);
  cuda::check_cuda(op, "left", left_in);
  const c10::cuda::CUDAGuard guard(left_in.device());
  const auto left = left_in.contiguous(), right = right_in.contiguous();
  const int64_t B = left.size(0), C = left.size(1), H = left.size(2), W = left.size(3), D = max_disp;
  auto volume = at::empty({B, 2 * C, D, H, W}, left.options());
  if (volume.numel() == 0) return volume;
  cuda::checked_int(op, H * W);
  DCVSM_DISPATCH_FLOATING_TYPES(left.scalar_type(), "concat_volume", [&] {
    concat_forward_kernel<scalar_t><<<cuda::grid_size(op, B * 2 * C * D), kThreads, 0, current_stream()>>>(
        left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(), volume.mutable_data_ptr<scalar_t>(),
        cuda::checked_int(op, C), cuda::checked_int(op, D), H, W);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return volume;
}

std::tuple<at::Tensor, at::Tensor> concat_volume_backward(const at::Tensor& grad_in) {
  const char* op = "concat_volume_backward";
  check_floating(op, "grad_volume", grad_in, 5);
  TORCH_CHECK_VALUE(grad_in.size(1) % 2 == 0, op, ": grad_volume must have 2C channels, got ", grad_in.size(1));
  cuda::check_cuda(op, "grad_volume", grad_in);
  const c10::cuda::CUDAGuard guard(grad_in.device());
  const auto grad = grad_in.contiguous();
  const int64_t B = grad.size(0), C = grad.size(1) / 2, D = grad.size(2), H = grad.size(3), W = grad.size(4);
  auto grad_left = at::empty({B, C, H, W}, grad.options());
  auto grad_right = at::empty({B, C, H, W}, grad.options());
  if (grad_left.numel() == 0) return {grad_left, grad_right};
  const int pixel_blocks = static_cast<int>(ceil_div(cuda::checked_int(op, H * W), kThreads));
  DCVSM_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "concat_volume_backward", [&] {
    concat_backward_kernel<scalar_t><<<cuda::grid_size(op, B * 2 * C * pixel_blocks), kThreads, 0, current_stream()>>>(
        grad.const_data_ptr<scalar_t>(), grad_left.mutable_data_ptr<scalar_t>(), grad_right.mutable_data_ptr<scalar_t>(),
        cuda::checked_int(op, C), cuda::checked_int(op, D), H, W, pixel_blocks);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_left, grad_right};
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) {
  m.impl("concat_volume", &concat_volume);
  m.impl("concat_volume_backward", &concat_volume_backward);
}

}  // namespace dcvsm_ext

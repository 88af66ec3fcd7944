// Context (superpixel) upsampling on the GPU: out[b, Y, X] = sum over the 3x3 neighbours k of the
// quarter-resolution parent (Y/4, X/4) of weights[b, k, Y, X] * disparity[b, 0, Y/4 + dy_k, X/4 + dx_k],
// zero outside the image; k = 3 (dy + 1) + (dx + 1), the order of F.unfold. A thread owns the 4
// children of one parent along a full-resolution row (one 4-vector of each weight plane).
//
// Backward: grad_weights[b, k, Y, X] = grad[b, Y, X] * neighbour k, and grad_disparity gathers, for
// each pixel, the child sums S_k(parent) = sum over the 16 children of grad * weights[k] of the 9
// parents that see it as their neighbour k. The first kernel writes grad_weights and S (reducing each
// parent's 4 child rows in shared memory, in a fixed order), the second gathers S: no atomics.
#include <torch/library.h>

#include "../checks.h"
#include "cuda_utils.cuh"

namespace dcvsm_ext {
namespace {

using cuda::ceil_div;
using cuda::current_stream;

constexpr int kNeighbours = 9;
constexpr int kThreads = 256;
constexpr int kParentsPerBlock = 32;  // backward block: 32 parents x their 4 child rows

// disparity[b, 0, y, x] or 0 outside the h x w image.
template <typename scalar_t>
__device__ __forceinline__ at::opmath_type<scalar_t> neighbour(const scalar_t* disparity, int h, int w, int y, int x) {
  using acc_t = at::opmath_type<scalar_t>;
  return y >= 0 && y < h && x >= 0 && x < w ? static_cast<acc_t>(disparity[y * w + x]) : acc_t(0);
}

// Thread (b, Y, px): out[b, Y, 4 px .. 4 px + 3].
template <typename scalar_t>
__global__ void upsample_forward_kernel(const scalar_t* __restrict__ disparity, const scalar_t* __restrict__ weights,
                                        scalar_t* __restrict__ out, int64_t threads, int h, int w) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (i >= threads) return;
  const int Hu = 4 * h, Wu = 4 * w, px = i % w, Y = (i / w) % Hu;
  const int64_t b = i / (int64_t(w) * Hu), full_plane = int64_t(Hu) * Wu;
  const scalar_t* disp = disparity + b * h * w;
  const int64_t offset = int64_t(Y) * Wu + 4 * px;
  acc_t sum[4] = {};
#pragma unroll
  for (int k = 0; k < kNeighbours; ++k) {
    const acc_t v = neighbour(disp, h, w, Y / 4 + k / 3 - 1, px + k % 3 - 1);
    const auto wk = cuda::load4(weights + (b * kNeighbours + k) * full_plane + offset);
#pragma unroll
    for (int t = 0; t < 4; ++t) sum[t] += static_cast<acc_t>(wk.v[t]) * v;
  }
  cuda::Vec4<scalar_t> result;
#pragma unroll
  for (int t = 0; t < 4; ++t) result.v[t] = static_cast<scalar_t>(sum[t]);
  cuda::store4(out + b * full_plane + offset, result);
}

// Block (b, parent row py, 32 parents from px0), threads (parent, child row s). Writes
// grad_weights for the 4 x 4 children of each parent and child_sums[b, k, py, px] = S_k.
template <typename scalar_t>
__global__ void upsample_backward_weights_kernel(const scalar_t* __restrict__ grad, const scalar_t* __restrict__ disparity,
                                                 const scalar_t* __restrict__ weights, scalar_t* __restrict__ grad_weights,
                                                 at::opmath_type<scalar_t>* __restrict__ child_sums, int h, int w,
                                                 int parent_tiles) {
  using acc_t = at::opmath_type<scalar_t>;
  __shared__ acc_t partial[kNeighbours][4][kParentsPerBlock];
  const int tile = blockIdx.x % parent_tiles, py = (blockIdx.x / parent_tiles) % h;
  const int64_t b = blockIdx.x / (int64_t(parent_tiles) * h);
  const int px = tile * kParentsPerBlock + threadIdx.x, s = threadIdx.y;
  const int Wu = 4 * w;
  const int64_t full_plane = int64_t(4 * h) * Wu, offset = int64_t(4 * py + s) * Wu + 4 * px;
  const scalar_t* disp = disparity + b * h * w;
  if (px < w) {
    const auto g = cuda::load4(grad + b * full_plane + offset);
#pragma unroll
    for (int k = 0; k < kNeighbours; ++k) {
      const acc_t v = neighbour(disp, h, w, py + k / 3 - 1, px + k % 3 - 1);
      const int64_t wi = (b * kNeighbours + k) * full_plane + offset;
      const auto wk = cuda::load4(weights + wi);
      cuda::Vec4<scalar_t> gw;
      acc_t children = 0;
#pragma unroll
      for (int t = 0; t < 4; ++t) {
        const acc_t gt = static_cast<acc_t>(g.v[t]);
        gw.v[t] = static_cast<scalar_t>(gt * v);
        children += gt * static_cast<acc_t>(wk.v[t]);
      }
      cuda::store4(grad_weights + wi, gw);
      partial[k][s][threadIdx.x] = children;
    }
  }
  __syncthreads();
  if (px >= w) return;
  // Each of the 4 child rows of this thread's parent reduces some of the 9 sums, rows in order.
  for (int k = s; k < kNeighbours; k += 4) {
    const acc_t total = ((partial[k][0][threadIdx.x] + partial[k][1][threadIdx.x]) + partial[k][2][threadIdx.x]) +
                        partial[k][3][threadIdx.x];
    child_sums[((b * kNeighbours + k) * h + py) * w + px] = total;
  }
}

// Thread (b, y, x): grad_disparity = sum over k of S_k at the parent (y - dy_k, x - dx_k).
template <typename scalar_t>
__global__ void upsample_backward_disparity_kernel(const at::opmath_type<scalar_t>* __restrict__ child_sums,
                                                   scalar_t* __restrict__ grad_disparity, int64_t pixels, int h, int w) {
  using acc_t = at::opmath_type<scalar_t>;
  const int64_t i = blockIdx.x * int64_t(blockDim.x) + threadIdx.x;
  if (i >= pixels) return;
  const int x = i % w, y = (i / w) % h;
  const int64_t b = i / (int64_t(h) * w);
  acc_t sum = 0;
#pragma unroll
  for (int k = 0; k < kNeighbours; ++k) {
    const int parent_y = y - (k / 3 - 1), parent_x = x - (k % 3 - 1);
    if (parent_y >= 0 && parent_y < h && parent_x >= 0 && parent_x < w)
      sum += child_sums[((b * kNeighbours + k) * h + parent_y) * w + parent_x];
  }
  grad_disparity[i] = static_cast<scalar_t>(sum);
}

at::Tensor context_upsample(const at::Tensor& disparity_in, const at::Tensor& weights_in) {
  const char* op = "context_upsample";
  check_upsample(op, disparity_in, weights_in);
  cuda::check_cuda(op, "disparity", disparity_in);
  const c10::cuda::CUDAGuard guard(disparity_in.device());
  const auto disparity = disparity_in.contiguous(), weights = weights_in.contiguous();
  const int64_t B = disparity.size(0), h = disparity.size(2), w = disparity.size(3);
  auto out = at::empty({B, 4 * h, 4 * w}, disparity.options());
  if (out.numel() == 0) return out;
  const int64_t threads = B * 4 * h * w;
  DCVSM_DISPATCH_FLOATING_TYPES(disparity.scalar_type(), "context_upsample", [&] {
    upsample_forward_kernel<scalar_t><<<cuda::grid_size(op, ceil_div(threads, kThreads)), kThreads, 0, current_stream()>>>(
        disparity.const_data_ptr<scalar_t>(), weights.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(),
        threads, cuda::checked_int(op, h), cuda::checked_int(op, w));
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

std::tuple<at::Tensor, at::Tensor> context_upsample_backward(const at::Tensor& grad_in, const at::Tensor& disparity_in,
                                                             const at::Tensor& weights_in) {
  const char* op = "context_upsample_backward";
  check_upsample(op, disparity_in, weights_in);
  check_floating(op, "grad_upsampled", grad_in, 3);
  const int64_t B = disparity_in.size(0), h = disparity_in.size(2), w = disparity_in.size(3);
  TORCH_CHECK_VALUE(grad_in.sizes() == at::IntArrayRef({B, 4 * h, 4 * w}), op, ": grad_upsampled ",
                    "must be [B, 4h, 4w], got ", grad_in.sizes());
  check_same_device_dtype(op, grad_in, disparity_in);
  cuda::check_cuda(op, "disparity", disparity_in);
  const c10::cuda::CUDAGuard guard(disparity_in.device());
  const auto grad = grad_in.contiguous(), disparity = disparity_in.contiguous(), weights = weights_in.contiguous();
  auto grad_disparity = at::empty_like(disparity);
  auto grad_weights = at::empty_like(weights);
  if (grad_disparity.numel() == 0) return {grad_disparity, grad_weights};
  auto child_sums = at::empty({B, 9, h, w}, disparity.options().dtype(at::toOpMathType(disparity.scalar_type())));
  const int parent_tiles = static_cast<int>(ceil_div(w, kParentsPerBlock));
  const int64_t pixels = B * h * w;
  DCVSM_DISPATCH_FLOATING_TYPES(disparity.scalar_type(), "context_upsample_backward", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    upsample_backward_weights_kernel<scalar_t>
        <<<cuda::grid_size(op, B * h * parent_tiles), dim3(kParentsPerBlock, 4), 0, current_stream()>>>(
            grad.const_data_ptr<scalar_t>(), disparity.const_data_ptr<scalar_t>(), weights.const_data_ptr<scalar_t>(),
            grad_weights.mutable_data_ptr<scalar_t>(), child_sums.mutable_data_ptr<acc_t>(), cuda::checked_int(op, h),
            cuda::checked_int(op, w), parent_tiles);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
    upsample_backward_disparity_kernel<scalar_t>
        <<<cuda::grid_size(op, ceil_div(pixels, kThreads)), kThreads, 0, current_stream()>>>(
            child_sums.const_data_ptr<acc_t>(), grad_disparity.mutable_data_ptr<scalar_t>(), pixels, h, w);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_disparity, grad_weights};
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CUDA, m) {
  m.impl("context_upsample", &context_upsample);
  m.impl("context_upsample_backward", &context_upsample_backward);
}

}  // namespace dcvsm_ext

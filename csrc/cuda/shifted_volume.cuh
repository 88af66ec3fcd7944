// The kernels shared by the correlation-like volumes on the GPU (gwc, gwc_subtract, norm_correlation):
//   volume[b, g, d, y, x] = scale * sum over the channels c of group g of cost(left[b, c, y, x], right[b, c, y, x - d])
// for x >= d, and 0 for x < d (written explicitly: the cost against a missing right pixel need not be 0).
//
// Forward. A block owns (batch, group, row, 128 columns, up to 64 disparities) and stages the group's
// left rows, and the right rows with a halo of its disparities to the left, in shared memory, 16
// channels at a time. Each thread keeps 4 columns x 8 disparities of sums in registers: per channel
// it reads one 4-vector of left and three of right (the 11 right values its 32 pairs need), so 4
// shared-memory loads serve 32 costs. Stores are 4-vectors, a warp writing 128 consecutive columns.
//
// Backward, as two gathers (each output element has one owner thread: no atomics, deterministic):
//   grad_left[c][x]   = scale * sum_d dleft (G[d][x],     left[c][x],     right[c][x - d])
//   grad_right[c][x'] = scale * sum_d dright(G[d][x' + d], left[c][x' + d], right[c][x'])
// A block owns (batch, group, row, 128 columns, up to 16 channels of the group); half its warps gather
// grad_left, half grad_right, each thread 4 columns x 4 channels. The disparities are walked 16 at a
// time through shared memory, 4 at a step: the shifted operand (right for grad_left, left for
// grad_right) slides through a register window of 8 columns that takes one new 4-vector per step.
#pragma once

#include <ATen/ATen.h>

#include <algorithm>
#include <tuple>

#include "../checks.h"
#include "cuda_utils.cuh"

namespace dcvsm_ext {
namespace cuda {

// The correlation cost (gwc and norm_correlation) and its partial derivatives, each times g.
struct ProductCost {
  template <typename T>
  __device__ T operator()(T l, T r) const { return l * r; }
  template <typename T>
  __device__ T dleft(T g, T l, T r) const { return g * r; }
  template <typename T>
  __device__ T dright(T g, T l, T r) const { return g * l; }
};

namespace volume {

constexpr int kLanes = 32;                // threads of a warp, side by side along x
constexpr int kCols = 4;                  // consecutive columns per thread
constexpr int kTileX = kLanes * kCols;    // columns per block
constexpr int kChannels = 16;             // channels staged in shared memory at once
constexpr int kDisps = 8;                 // forward: disparities per thread
constexpr int kMaxDispWarps = 8;          // forward: up to 64 disparities per block
constexpr int kGradChannels = 4;          // backward: channels per thread
constexpr int kGradDisps = 16;            // backward: disparities staged at once (a multiple of 4)
constexpr int kMaxGradWarps = 2 * kChannels / kGradChannels;

struct Shape {
  int64_t batch;
  int channels, height, width, groups, disparities;
  __host__ __device__ int per_group() const { return channels / groups; }
  // Offset of (batch * groups + group, channel 0 of the group, row y) in a [B, C, H, W] tensor.
  __host__ __device__ int64_t feature_row(int64_t bg, int y) const {
    const int64_t b = bg / groups, g = bg % groups;
    return ((b * channels + g * per_group()) * height + y) * int64_t(width);
  }
  // Offset of (batch * groups + group, d, row y) in the [B, G, D, H, W] volume.
  __host__ __device__ int64_t volume_row(int64_t bg, int d, int y) const {
    return ((bg * disparities + d) * height + y) * int64_t(width);
  }
  __host__ __device__ int64_t plane() const { return int64_t(height) * width; }
};

// out[0, 4) = p[0, 4), one vector load (p is 4-aligned).
template <typename T>
__device__ __forceinline__ void load_cols(const T* p, T* out) {
  const Vec4<T> v = load4(p);
#pragma unroll
  for (int j = 0; j < kCols; ++j) out[j] = v.v[j];
}

// Writes the 4 columns [x, x + 4) of one output row: one vector store where the row length allows
// (every 4-column group is then in range and aligned), else element by element up to the width.
template <typename scalar_t, typename acc_t>
__device__ __forceinline__ void store_cols(scalar_t* row, int x, int width, const acc_t (&value)[kCols]) {
  Vec4<scalar_t> v;
#pragma unroll
  for (int j = 0; j < kCols; ++j) v.v[j] = static_cast<scalar_t>(value[j]);
  if (width % kCols == 0) {
    cuda::store4(row + x, v);
  } else {
#pragma unroll
    for (int j = 0; j < kCols; ++j)
      if (x + j < width) row[x + j] = v.v[j];
  }
}

// Grid: one block per (column tile, disparity chunk, row, batch * group), flattened; block
// (kLanes, disparity warps). Shared memory: left [kChannels][kTileX], right [kChannels][kTileX + block
// disparities], in the accumulation type.
template <typename scalar_t, typename Cost>
__global__ void __launch_bounds__(kLanes * kMaxDispWarps)
    forward_kernel(const scalar_t* __restrict__ left, const scalar_t* __restrict__ right,
                   scalar_t* __restrict__ volume, Shape s, int x_tiles, int disp_chunks,
                   at::opmath_type<scalar_t> scale, Cost cost) {
  using acc_t = at::opmath_type<scalar_t>;
  extern __shared__ __align__(16) unsigned char shared[];
  const int disp_warps = blockDim.y, block_disps = disp_warps * kDisps, right_width = kTileX + block_disps;
  acc_t* left_tile = reinterpret_cast<acc_t*>(shared);
  acc_t* right_tile = left_tile + kChannels * kTileX;

  int64_t block = blockIdx.x;
  const int tile = block % x_tiles;
  block /= x_tiles;
  const int chunk = block % disp_chunks;
  block /= disp_chunks;
  const int y = block % s.height;
  const int64_t bg = block / s.height;
  const int x0 = tile * kTileX, d0 = chunk * block_disps;
  const int right_x0 = x0 - d0 - block_disps;  // the column of right_tile[.][0]
  const int lane = threadIdx.x, warp = threadIdx.y;
  const int cpg = s.per_group();
  const int64_t plane = s.plane(), row = s.feature_row(bg, y);

  // This thread: columns x0 + 4 lane + j (j < 4), disparities d0 + 8 warp + k (k < 8). Its window
  // r[i] holds right at column (x0 + 4 lane) - (d0 + 8 warp) - 8 + i, so pair (j, k) reads r[j - k + 8].
  const int left_at = kCols * lane, right_at = block_disps - kDisps + kCols * lane - kDisps * warp;
  acc_t sum[kDisps][kCols] = {};
  for (int c0 = 0; c0 < cpg; c0 += kChannels) {
    const int nc = min(kChannels, cpg - c0);
    __syncthreads();  // the previous chunk's reads are done
    for (int c = warp; c < nc; c += disp_warps) {
      const scalar_t* l = left + row + (c0 + c) * plane;
      const scalar_t* r = right + row + (c0 + c) * plane;
#pragma unroll
      for (int i = lane; i < kTileX; i += kLanes) {
        const int x = x0 + i;
        left_tile[c * kTileX + i] = x < s.width ? static_cast<acc_t>(l[x]) : acc_t(0);
      }
      for (int i = lane; i < right_width; i += kLanes) {
        const int x = right_x0 + i;
        right_tile[c * right_width + i] = x >= 0 && x < s.width ? static_cast<acc_t>(r[x]) : acc_t(0);
      }
    }
    __syncthreads();
#pragma unroll 2
    for (int c = 0; c < nc; ++c) {
      acc_t l[kCols], r[kCols + kDisps];
      const acc_t* rc = right_tile + c * right_width + right_at;
      load_cols(left_tile + c * kTileX + left_at, l);
      load_cols(rc, r);
      load_cols(rc + 4, r + 4);
      load_cols(rc + 8, r + 8);
#pragma unroll
      for (int k = 0; k < kDisps; ++k)
#pragma unroll
        for (int j = 0; j < kCols; ++j) sum[k][j] += cost(l[j], r[j - k + kDisps]);
    }
  }

  const int x = x0 + left_at;
  if (x >= s.width) return;
#pragma unroll
  for (int k = 0; k < kDisps; ++k) {
    const int d = d0 + kDisps * warp + k;
    if (d >= s.disparities) break;
    acc_t value[kCols];
#pragma unroll
    for (int j = 0; j < kCols; ++j) value[j] = x + j >= d ? sum[k][j] * scale : acc_t(0);
    store_cols(volume + s.volume_row(bg, d, y), x, s.width, value);
  }
}

// Grid: one block per (column tile, channel chunk, row, batch * group), flattened; block (kLanes,
// 2 x channel warps): warps [0, n) gather grad_left, warps [n, 2n) grad_right, n = blockDim.y / 2.
// Shared memory, in the accumulation type (column x0 + i at index i unless noted):
//   grad_tile    [kGradDisps][kTileX]               G[d][x], 0 where x < d
//   sheared_tile [kGradDisps][kTileX]               G[d][x + d]
//   right_tile   [block channels][kTileX + kGradDisps]  right, starting at column x0 - d0 - kGradDisps
//   left_tile    [block channels][kTileX + kGradDisps]  left, starting at column x0 + d0
// (d0: the first disparity of the staged chunk). Every element outside the image, a disparity >= D or
// a channel past the group is 0, so it adds nothing (each derivative is a multiple of G).
// Two blocks per multiprocessor: without that bound ptxas caps the kernel at 80 registers and spills.
template <typename scalar_t, typename Cost>
__global__ void __launch_bounds__(kLanes * kMaxGradWarps, 2)
    backward_kernel(const scalar_t* __restrict__ grad_volume, const scalar_t* __restrict__ left,
                    const scalar_t* __restrict__ right, scalar_t* __restrict__ grad_left,
                    scalar_t* __restrict__ grad_right, Shape s, int x_tiles, int channel_chunks,
                    at::opmath_type<scalar_t> scale, Cost cost) {
  using acc_t = at::opmath_type<scalar_t>;
  extern __shared__ __align__(16) unsigned char shared[];
  const int side_warps = blockDim.y / 2, block_channels = side_warps * kGradChannels;
  constexpr int halo_width = kTileX + kGradDisps;
  acc_t* grad_tile = reinterpret_cast<acc_t*>(shared);
  acc_t* sheared_tile = grad_tile + kGradDisps * kTileX;
  acc_t* right_tile = sheared_tile + kGradDisps * kTileX;
  acc_t* left_tile = right_tile + block_channels * halo_width;

  int64_t block = blockIdx.x;
  const int tile = block % x_tiles;
  block /= x_tiles;
  const int chunk = block % channel_chunks;
  block /= channel_chunks;
  const int y = block % s.height;
  const int64_t bg = block / s.height;
  const int x0 = tile * kTileX, c_first = chunk * block_channels;
  const int lane = threadIdx.x, warp = threadIdx.y;
  const int cpg = s.per_group(), W = s.width;
  const int64_t plane = s.plane(), row = s.feature_row(bg, y);
  // Disparities >= W see no pixel: their gradient terms are all 0.
  const int disparities = min(s.disparities, W);

  const bool gathers_left = warp < side_warps;
  const int tc = (gathers_left ? warp : warp - side_warps) * kGradChannels;  // within the block's channels
  const int x = x0 + kCols * lane;

  // The operand that does not shift: left[c][x + j] for grad_left, right[c][x + j] for grad_right.
  acc_t fixed[kGradChannels][kCols], sum[kGradChannels][kCols] = {};
  {
    const scalar_t* src = gathers_left ? left : right;
#pragma unroll
    for (int c = 0; c < kGradChannels; ++c) {
      const int channel = c_first + tc + c;
#pragma unroll
      for (int j = 0; j < kCols; ++j)
        fixed[c][j] = channel < cpg && x + j < W ? static_cast<acc_t>(src[row + channel * plane + x + j]) : acc_t(0);
    }
  }

  for (int d0 = 0; d0 < disparities; d0 += kGradDisps) {
    __syncthreads();  // the previous chunk's reads are done
    for (int dd = warp; dd < kGradDisps; dd += blockDim.y) {
      const int d = d0 + dd;
      const scalar_t* g = grad_volume + s.volume_row(bg, min(d, s.disparities - 1), y);
#pragma unroll
      for (int i = lane; i < kTileX; i += kLanes) {
        const int xg = x0 + i, xs = x0 + i + d;
        grad_tile[dd * kTileX + i] = d < disparities && xg >= d && xg < W ? static_cast<acc_t>(g[xg]) : acc_t(0);
        sheared_tile[dd * kTileX + i] = d < disparities && xs < W ? static_cast<acc_t>(g[xs]) : acc_t(0);
      }
    }
    for (int c = warp; c < block_channels; c += blockDim.y) {
      const int channel = c_first + c;
      const int64_t offset = row + min(channel, cpg - 1) * plane;  // channels past the group stage 0
      const scalar_t* l = left + offset;
      const scalar_t* r = right + offset;
      for (int i = lane; i < halo_width; i += kLanes) {
        const int xr = x0 - d0 - kGradDisps + i, xl = x0 + d0 + i;
        right_tile[c * halo_width + i] = channel < cpg && xr >= 0 && xr < W ? static_cast<acc_t>(r[xr]) : acc_t(0);
        left_tile[c * halo_width + i] = channel < cpg && xl < W ? static_cast<acc_t>(l[xl]) : acc_t(0);
      }
    }
    __syncthreads();

    // Step q covers disparities d0 + 4q + t (t < 4). Both windows are 8 columns, lo then hi.
    acc_t lo[kGradChannels][kCols], hi[kGradChannels][kCols];
    if (gathers_left) {
      // right[c][x + j - d] = window[4 + j - t], the window starting at column x - d0 - 4q - 4, which
      // is right_tile index 4 lane + kGradDisps - 4q - 4: each step shifts it 4 columns left.
      const acc_t* rt = right_tile + tc * halo_width + kCols * lane + kGradDisps;
#pragma unroll
      for (int c = 0; c < kGradChannels; ++c) load_cols(rt + c * halo_width, hi[c]);
#pragma unroll
      for (int q = 0; q < kGradDisps / 4; ++q) {
#pragma unroll
        for (int c = 0; c < kGradChannels; ++c) load_cols(rt + c * halo_width - 4 * q - 4, lo[c]);
#pragma unroll
        for (int t = 0; t < 4; ++t) {
          acc_t g[kCols];
          load_cols(grad_tile + (4 * q + t) * kTileX + kCols * lane, g);
#pragma unroll
          for (int c = 0; c < kGradChannels; ++c)
#pragma unroll
            for (int j = 0; j < kCols; ++j) {
              const int i = 4 + j - t;
              const acc_t r = i >= 4 ? hi[c][i - 4] : lo[c][i];
              sum[c][j] += cost.dleft(g[j], fixed[c][j], r);
            }
        }
#pragma unroll
        for (int c = 0; c < kGradChannels; ++c)
#pragma unroll
          for (int j = 0; j < kCols; ++j) hi[c][j] = lo[c][j];
      }
    } else {
      // left[c][x + j + d] = window[j + t], the window starting at column x + d0 + 4q, which is
      // left_tile index 4 lane + 4q: each step shifts it 4 columns right.
      const acc_t* lt = left_tile + tc * halo_width + kCols * lane;
#pragma unroll
      for (int c = 0; c < kGradChannels; ++c) load_cols(lt + c * halo_width, lo[c]);
#pragma unroll
      for (int q = 0; q < kGradDisps / 4; ++q) {
#pragma unroll
        for (int c = 0; c < kGradChannels; ++c) load_cols(lt + c * halo_width + 4 * q + 4, hi[c]);
#pragma unroll
        for (int t = 0; t < 4; ++t) {
          acc_t g[kCols];
          load_cols(sheared_tile + (4 * q + t) * kTileX + kCols * lane, g);
#pragma unroll
          for (int c = 0; c < kGradChannels; ++c)
#pragma unroll
            for (int j = 0; j < kCols; ++j) {
              const int i = j + t;
              const acc_t l = i < 4 ? lo[c][i] : hi[c][i - 4];
              sum[c][j] += cost.dright(g[j], l, fixed[c][j]);
            }
        }
#pragma unroll
        for (int c = 0; c < kGradChannels; ++c)
#pragma unroll
          for (int j = 0; j < kCols; ++j) lo[c][j] = hi[c][j];
      }
    }
  }

  if (x >= W) return;
  scalar_t* out = gathers_left ? grad_left : grad_right;
#pragma unroll
  for (int c = 0; c < kGradChannels; ++c) {
    const int channel = c_first + tc + c;
    if (channel >= cpg) break;
    acc_t value[kCols];
#pragma unroll
    for (int j = 0; j < kCols; ++j) value[j] = sum[c][j] * scale;
    store_cols(out + row + channel * plane, x, W, value);
  }
}

inline Shape shape_of(const char* op, const at::Tensor& left, int64_t max_disp, int64_t num_groups) {
  return {left.size(0),          checked_int(op, left.size(1)), checked_int(op, left.size(2)),
          checked_int(op, left.size(3)), checked_int(op, num_groups), checked_int(op, max_disp)};
}

}  // namespace volume

// The ops around the kernels: checks, device guard, contiguous inputs, a fresh output, the dtype
// dispatch; `cost` as in ProductCost. Each summed element is multiplied by `factor`, and divided by
// the channels per group where `mean` is set (as the CPU kernels do).
template <typename Cost>
at::Tensor shifted_volume_forward(const char* op, const at::Tensor& left_in, const at::Tensor& right_in,
                                  int64_t max_disp, int64_t num_groups, bool mean, double factor, Cost cost) {
  using namespace volume;
  check_feature_pair(op, left_in, right_in, max_disp, num_groups);
  check_cuda(op, "left", left_in);
  const c10::cuda::CUDAGuard guard(left_in.device());
  const auto left = left_in.contiguous(), right = right_in.contiguous();
  const Shape s = shape_of(op, left, max_disp, num_groups);
  const double scale = mean && s.per_group() > 0 ? factor / s.per_group() : factor;
  auto out = at::empty({s.batch, num_groups, max_disp, s.height, s.width}, left.options());
  if (out.numel() == 0) return out;

  const int disp_warps = static_cast<int>(std::min<int64_t>(ceil_div(max_disp, kDisps), kMaxDispWarps));
  const int disp_chunks = static_cast<int>(ceil_div(max_disp, disp_warps * kDisps));
  const int x_tiles = static_cast<int>(ceil_div(s.width, kTileX));
  const unsigned int blocks = grid_size(op, int64_t(x_tiles) * disp_chunks * s.height * s.batch * s.groups);
  DCVSM_DISPATCH_FLOATING_TYPES(left.scalar_type(), "shifted_volume", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const size_t shared = sizeof(acc_t) * kChannels * (2 * kTileX + disp_warps * kDisps);
    auto kernel = forward_kernel<scalar_t, Cost>;
    allow_shared_memory(kernel, shared);
    kernel<<<blocks, dim3(kLanes, disp_warps), shared, current_stream()>>>(
        left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(), out.mutable_data_ptr<scalar_t>(), s,
        x_tiles, disp_chunks, static_cast<acc_t>(scale), cost);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return out;
}

template <typename Cost>
std::tuple<at::Tensor, at::Tensor> shifted_volume_backward(const char* op, const at::Tensor& grad_in,
                                                           const at::Tensor& left_in, const at::Tensor& right_in,
                                                           int64_t max_disp, int64_t num_groups, bool mean,
                                                           double factor, Cost cost) {
  using namespace volume;
  check_feature_pair(op, left_in, right_in, max_disp, num_groups);
  check_volume_grad(op, grad_in, left_in, num_groups, max_disp);
  check_cuda(op, "left", left_in);
  const c10::cuda::CUDAGuard guard(left_in.device());
  const auto grad = grad_in.contiguous(), left = left_in.contiguous(), right = right_in.contiguous();
  const Shape s = shape_of(op, left, max_disp, num_groups);
  const double scale = mean && s.per_group() > 0 ? factor / s.per_group() : factor;
  auto grad_left = at::empty_like(left), grad_right = at::empty_like(right);
  if (left.numel() == 0) return {grad_left, grad_right};

  const int side_warps = static_cast<int>(ceil_div(std::min(s.per_group(), kChannels), kGradChannels));
  const int channel_chunks = static_cast<int>(ceil_div(s.per_group(), side_warps * kGradChannels));
  const int x_tiles = static_cast<int>(ceil_div(s.width, kTileX));
  const unsigned int blocks = grid_size(op, int64_t(x_tiles) * channel_chunks * s.height * s.batch * s.groups);
  DCVSM_DISPATCH_FLOATING_TYPES(left.scalar_type(), "shifted_volume", [&] {
    using acc_t = at::opmath_type<scalar_t>;
    const size_t shared =
        sizeof(acc_t) * (2 * kGradDisps * kTileX + 2 * side_warps * kGradChannels * (kTileX + kGradDisps));
    auto kernel = backward_kernel<scalar_t, Cost>;
    allow_shared_memory(kernel, shared);
    kernel<<<blocks, dim3(kLanes, 2 * side_warps), shared, current_stream()>>>(
        grad.const_data_ptr<scalar_t>(), left.const_data_ptr<scalar_t>(), right.const_data_ptr<scalar_t>(),
        grad_left.mutable_data_ptr<scalar_t>(), grad_right.mutable_data_ptr<scalar_t>(), s, x_tiles, channel_chunks,
        static_cast<acc_t>(scale), cost);
    C10_CUDA_KERNEL_LAUNCH_CHECK();
  });
  return {grad_left, grad_right};
}

}  // namespace cuda
}  // namespace dcvsm_ext

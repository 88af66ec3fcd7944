// conv3x3_winograd on the CPU (the algorithm: ../winograd.h). Layout: NHWC in and out (channels are the
// vectorised inner loop of both transforms). Tiles go in blocks small enough that a block's transformed
// input and products stay in cache; each block's 36 products are one bmm.
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <vector>

#include "../winograd.h"
#include "cpu_utils.h"
#include "epilogue_row.h"

namespace dcvsm_ext {
namespace {

using namespace winograd;

constexpr int64_t kBlockTiles = 96;  // tiles per block (the gemms' n)

// U[p][c][k] = (G g G^T)[p] for the filter g = weight[k][c], computed in double.
template <typename T>
void transform_weights(const T* weight, T* u, int64_t K, int64_t C) {
  at::parallel_for(0, K * C, 64, [&](int64_t begin, int64_t end) {
    for (int64_t kc = begin; kc < end; ++kc) {
      const int64_t k = kc / C, c = kc % C;
      transform_filter(weight + kc * 9, u + c * K + k, C * K);
    }
  });
}

// B^T applied to six rows of n values each (in[0..5]); result row i goes to out + i * out_stride.
// Vectorises over the n values.
template <typename T>
DCVSM_SIMD_CLONES void input_rows(const T* const* in, T* out, int64_t out_stride, int64_t n) {
  const T *d0 = in[0], *d1 = in[1], *d2 = in[2], *d3 = in[3], *d4 = in[4], *d5 = in[5];
  T *r0 = out, *r1 = out + out_stride, *r2 = r1 + out_stride, *r3 = r2 + out_stride, *r4 = r3 + out_stride,
    *r5 = r4 + out_stride;
#pragma omp simd
  for (int64_t c = 0; c < n; ++c)
    input_1d(d0[c], d1[c], d2[c], d3[c], d4[c], d5[c], r0[c], r1[c], r2[c], r3[c], r4[c], r5[c]);
}

// A^T applied to six rows of n values each: four result rows.
template <typename T>
DCVSM_SIMD_CLONES void output_rows(const T* const* in, T* const* out, int64_t n) {
  const T *m0 = in[0], *m1 = in[1], *m2 = in[2], *m3 = in[3], *m4 = in[4], *m5 = in[5];
  T *s0 = out[0], *s1 = out[1], *s2 = out[2], *s3 = out[3];
#pragma omp simd
  for (int64_t c = 0; c < n; ++c)
    output_1d(m0[c], m1[c], m2[c], m3[c], m4[c], m5[c], s0[c], s1[c], s2[c], s3[c]);
}

template <typename T, bool kResidual, bool kAct>
void winograd(const Geometry& g, const T* x, const at::Tensor& u_all, const T* bias, const T* residual, T* out,
              T slope) {
  const int64_t C = g.C, K = g.K, H = g.H, W = g.W, d = g.d;
  const int64_t blocks = (g.tiles + kBlockTiles - 1) / kBlockTiles;
  at::parallel_for(0, blocks, 1, [&](int64_t block_begin, int64_t block_end) {
    std::vector<T> zeros(C, T(0)), rows(kPatch * kPatch * C), v(kPoints * kBlockTiles * C),
        m(kPoints * kBlockTiles * K), cols(kTile * kPatch * K), y(kTile * kTile * K);
    for (int64_t block = block_begin; block < block_end; ++block) {
      const int64_t first = block * kBlockTiles, count = std::min(kBlockTiles, g.tiles - first);
      // Input transform of each tile into V[p][tile][c].
      for (int64_t t = 0; t < count; ++t) {
        const auto [n, py, px, ty, tx] = tile_at(g, first + t);
        const T* patch[kPatch][kPatch];
        for (int64_t s = 0; s < kPatch; ++s) {
          const int64_t iy = py + d * (kTile * ty + s - 1);
          for (int64_t r = 0; r < kPatch; ++r) {
            const int64_t ix = px + d * (kTile * tx + r - 1);
            const bool inside = iy >= 0 && iy < H && ix >= 0 && ix < W;
            patch[s][r] = inside ? x + ((n * H + iy) * W + ix) * C : zeros.data();
          }
        }
        // Along the patch's rows (for each column r), then along its columns (for each result row i).
        for (int64_t r = 0; r < kPatch; ++r) {
          const T* column[kPatch] = {patch[0][r], patch[1][r], patch[2][r], patch[3][r], patch[4][r], patch[5][r]};
          input_rows(column, rows.data() + r * C, kPatch * C, C);  // rows[i][r][c]
        }
        for (int64_t i = 0; i < kPatch; ++i) {
          const T* row = rows.data() + i * kPatch * C;
          const T* in[kPatch] = {row, row + C, row + 2 * C, row + 3 * C, row + 4 * C, row + 5 * C};
          input_rows(in, v.data() + (i * kPatch * count + t) * C, count * C, C);  // V[6i + j][t][c]
        }
      }
      // M[p] (count x K) = V[p] (count x C) @ U[p] (C x K): one batched product over the 36 points (inside
      // parallel_for it runs on this thread). Contiguous operands: bmm_out takes a slow path for a strided
      // output (a partial last block in strides of kBlockTiles took 0.5 s on 2 threads).
      auto v_block = at::from_blob(v.data(), {kPoints, count, C}, u_all.options());
      auto m_block = at::from_blob(m.data(), {kPoints, count, K}, u_all.options());
      at::bmm_out(m_block, v_block, u_all);
      // Output transform, epilogue, store.
      for (int64_t t = 0; t < count; ++t) {
        const auto [n, py, px, ty, tx] = tile_at(g, first + t);
        for (int64_t j = 0; j < kPatch; ++j) {  // along rows, for each column j: cols[a][j][k]
          const T* in[kPatch];
          for (int64_t i = 0; i < kPatch; ++i) in[i] = m.data() + ((i * kPatch + j) * count + t) * K;
          T* res[kTile] = {cols.data() + j * K, cols.data() + (kPatch + j) * K, cols.data() + (2 * kPatch + j) * K,
                           cols.data() + (3 * kPatch + j) * K};
          output_rows(in, res, K);
        }
        for (int64_t a = 0; a < kTile; ++a) {  // along columns: y[a][b][k]
          const T* row = cols.data() + a * kPatch * K;
          const T* in[kPatch] = {row, row + K, row + 2 * K, row + 3 * K, row + 4 * K, row + 5 * K};
          T* res[kTile] = {y.data() + (a * kTile) * K, y.data() + (a * kTile + 1) * K, y.data() + (a * kTile + 2) * K,
                           y.data() + (a * kTile + 3) * K};
          output_rows(in, res, K);
        }
        for (int64_t a = 0; a < kTile; ++a) {
          const int64_t oy = py + d * (kTile * ty + a);
          if (oy >= H) break;
          for (int64_t b = 0; b < kTile; ++b) {
            const int64_t ox = px + d * (kTile * tx + b);
            if (ox >= W) break;
            const int64_t o = ((n * H + oy) * W + ox) * K;
            cpu::epilogue_row<T, true, kResidual, kAct>(y.data() + (a * kTile + b) * K,
                                                        kResidual ? residual + o : nullptr, bias, out + o, K, slope);
          }
        }
      }
    }
  });
}

at::Tensor conv3x3_winograd(const at::Tensor& x_in, const at::Tensor& weight_in, const at::Tensor& bias_in,
                            const c10::optional<at::Tensor>& residual_in, c10::optional<double> negative_slope,
                            int64_t dilation) {
  const Geometry g = geometry("conv3x3_winograd", x_in, weight_in, bias_in, residual_in, negative_slope, dilation);
  const int64_t N = g.N, C = g.C, K = g.K, H = g.H, W = g.W;
  const auto nhwc = at::MemoryFormat::ChannelsLast;
  // Allocated channels-last, not as a permuted NHWC tensor: a view would refuse in-place ops under autograd.
  auto out = cpu::empty_output({N, K, H, W}, x_in.options().memory_format(nhwc));
  if (out.numel() == 0) return out;
  const auto x = x_in.contiguous(nhwc), weight = weight_in.contiguous(), bias = bias_in.contiguous();
  const auto residual = residual_in.has_value() ? residual_in->contiguous(nhwc) : at::Tensor();
  AT_DISPATCH_FLOATING_TYPES(x.scalar_type(), "conv3x3_winograd", [&] {
    auto u = at::empty({kPoints, C, K}, weight.options());
    transform_weights(weight.const_data_ptr<scalar_t>(), u.mutable_data_ptr<scalar_t>(), K, C);
    const auto slope = static_cast<scalar_t>(negative_slope.value_or(0.0));
    const auto run = [&](auto with_residual, auto with_act) {
      winograd<scalar_t, decltype(with_residual)::value, decltype(with_act)::value>(
          g, x.const_data_ptr<scalar_t>(), u, bias.const_data_ptr<scalar_t>(),
          residual.defined() ? residual.const_data_ptr<scalar_t>() : nullptr, out.mutable_data_ptr<scalar_t>(), slope);
    };
    using Y = std::true_type;
    using F = std::false_type;
    const bool act = negative_slope.has_value();
    residual.defined() ? (act ? run(Y{}, Y{}) : run(Y{}, F{})) : (act ? run(F{}, Y{}) : run(F{}, F{}));
  });
  return out;
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) { m.impl("conv3x3_winograd", &conv3x3_winograd); }

}  // namespace dcvsm_ext

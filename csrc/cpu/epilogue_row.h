// One row of conv_epilogue's arithmetic, shared by its CPU kernel and by conv3x3_winograd's output stage:
// out = act(x + bias (+ residual)), one rounding per add, then LeakyReLU as torch computes it (slope 0:
// ReLU, 0 even at -inf where v * 0 would be NaN; NaN stays NaN). Written without short-circuits so that
// the loop vectorises.
#pragma once

#include <cstdint>

#include "cpu_utils.h"

namespace dcvsm_ext {
namespace cpu {

// A row of `len` elements: a channels-last pixel (its C channels, bias[j]) when kChannelsInRow, else a
// plane of a contiguous tensor (one channel, bias[0]).
template <typename T, bool kChannelsInRow, bool kResidual, bool kAct>
DCVSM_SIMD_CLONES void epilogue_row(const T* __restrict__ x, const T* __restrict__ residual,
                                    const T* __restrict__ bias, T* __restrict__ out, int64_t len, T slope) {
  const bool relu = slope == T(0);
#pragma omp simd
  for (int64_t j = 0; j < len; ++j) {
    T v = x[j] + bias[kChannelsInRow ? j : 0];
    if (kResidual) v = v + residual[j];
    const T negative = relu ? T(0) : v * slope;
    out[j] = !kAct || ((v > T(0)) | (v != v)) ? v : negative;
  }
}

}  // namespace cpu
}  // namespace dcvsm_ext

// The order in which topk_regression ranks costs, shared by the CPU and CUDA kernels: larger cost
// first, the smaller disparity first among equal costs, and NaN above everything (as torch.sort and
// torch.topk rank it, so a NaN cost gives a NaN disparity as the reference does).
#pragma once

#include <cstdint>

#include "host_device.h"

namespace dcvsm_ext {

// Whether cost a at disparity ai ranks before cost b at disparity bi. Branch-free (it vectorises).
template <typename T>
DCVSM_HOST_DEVICE bool ranks_before(T a, int64_t ai, T b, int64_t bi) {
  const bool a_nan = a != a, b_nan = b != b;
  return a > b || (a == b && ai < bi) || (a_nan && (!b_nan || ai < bi));
}

}  // namespace dcvsm_ext

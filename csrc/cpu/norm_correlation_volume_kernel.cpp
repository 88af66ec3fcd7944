// Norm correlation volume on the CPU. Each feature vector is divided by its L2 norm plus 1e-5 once
// (not once per disparity, as the loop formulation does); the volume is then the mean over channels
// of the product of the normalised vectors: the gwc loop with one group.
#include <torch/library.h>

#include "shifted_volume.h"

namespace dcvsm_ext {
namespace {

constexpr double kEps = 1e-5;

// Calls fn(b, y) for each (batch, row) in parallel.
template <typename Fn>
void for_each_row(const at::Tensor& t, Fn fn) {
  const int64_t H = t.size(2);
  at::parallel_for(0, t.size(0) * H, 1, [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) fn(task / H, task % H);
  });
}

// Returns features / (||features||_2 over channels + eps) and the norms [B, 1, H, W]. One pass of
// torch's own norm and division: the same normalised features as the reference, bit for bit (the
// volume's sums then differ as shifted_volume.h says); it is a small part of the op's time.
std::tuple<at::Tensor, at::Tensor> normalize(const at::Tensor& features) {
  auto norms = at::linalg_vector_norm(features, 2, {1}, /*keepdim=*/true);
  return {features / (norms + kEps), norms};
}

// The gradient through f / (||f|| + eps), given the gradient g of the normalised features. With
// n = ||f||, u = f / n, den = n + eps and t = <g, u>:
//   grad_f = g / den - f <g, f> / (n den^2) = ((g - u t) + u t eps / den) / den,
// the second form free of the cancellation the first suffers where den >> eps (it matters for C = 1,
// where g - u t is exactly 0). Where n = 0 the u terms vanish, as autograd through torch.norm gives.
at::Tensor normalize_backward(const at::Tensor& grad_normalized, const at::Tensor& features, const at::Tensor& norms) {
  const int64_t C = features.size(1), H = features.size(2), W = features.size(3);
  auto grad = at::empty_like(features);
  AT_DISPATCH_FLOATING_TYPES(features.scalar_type(), "normalize_backward", [&] {
    const scalar_t* gn = grad_normalized.const_data_ptr<scalar_t>();
    const scalar_t* f = features.const_data_ptr<scalar_t>();
    const scalar_t* norm = norms.const_data_ptr<scalar_t>();
    scalar_t* out = grad.mutable_data_ptr<scalar_t>();
    for_each_row(features, [&](int64_t b, int64_t y) {
      // u = f / n by division, not by a reciprocal: for C = 1 it is then exactly +-1 and g - u t exactly 0.
      const auto unit = [](scalar_t f, scalar_t n) { return n > scalar_t(0) ? f / n : scalar_t(0); };
      std::vector<scalar_t> t(W, scalar_t(0));
      const scalar_t* __restrict__ n = norm + (b * H + y) * W;
      for (int64_t c = 0; c < C; ++c) {
        const int64_t offset = ((b * C + c) * H + y) * W;
        for (int64_t x = 0; x < W; ++x) t[x] += gn[offset + x] * unit(f[offset + x], n[x]);
      }
      for (int64_t c = 0; c < C; ++c) {
        const int64_t offset = ((b * C + c) * H + y) * W;
        for (int64_t x = 0; x < W; ++x) {
          const scalar_t den = n[x] + scalar_t(kEps), ut = unit(f[offset + x], n[x]) * t[x];
          out[offset + x] = ((gn[offset + x] - ut) + ut * scalar_t(kEps) / den) / den;
        }
      }
    });
  });
  return grad;
}

at::Tensor norm_correlation_volume(const at::Tensor& left_in, const at::Tensor& right_in, int64_t max_disp) {
  check_feature_pair("norm_correlation_volume", left_in, right_in, max_disp, 1);
  const auto left = std::get<0>(normalize(left_in.contiguous()));
  const auto right = std::get<0>(normalize(right_in.contiguous()));
  return cpu::shifted_volume_forward("norm_correlation_volume", left, right, max_disp, 1, /*mean=*/true,
                                     cpu::product_cost);
}

std::tuple<at::Tensor, at::Tensor> norm_correlation_volume_backward(const at::Tensor& grad, const at::Tensor& left_in,
                                                                    const at::Tensor& right_in, int64_t max_disp) {
  check_feature_pair("norm_correlation_volume_backward", left_in, right_in, max_disp, 1);
  const auto left = left_in.contiguous(), right = right_in.contiguous();
  const auto [left_n, left_norm] = normalize(left);
  const auto [right_n, right_norm] = normalize(right);
  const auto [grad_left_n, grad_right_n] = cpu::shifted_volume_backward(
      "norm_correlation_volume_backward", grad, left_n, right_n, max_disp, 1, /*mean=*/true, 1.0, cpu::product_grad);
  return {normalize_backward(grad_left_n, left, left_norm), normalize_backward(grad_right_n, right, right_norm)};
}

}  // namespace

TORCH_LIBRARY_IMPL(dcvsm_ext, CPU, m) {
  m.impl("norm_correlation_volume", &norm_correlation_volume);
  m.impl("norm_correlation_volume_backward", &norm_correlation_volume_backward);
}

}  // namespace dcvsm_ext

// Float32 GroupNorm forward and backward as XLA FFI custom calls on the CPU
// (stereodiff_jax.onednn.group_norm). XLA:CPU's reductions of these per-(example, group)
// statistics took about seven times PyTorch's time in the small config's training step
// (issue 12); these loops read x twice in each direction and run on oneDNN's OpenMP pool.
//
// x is [B, S, C] row-major (S: the product of the middle axes), groups of C / G adjacent
// channels; each (example, group) is normalised over its S * C / G values.
//
// Forward: per-channel sums of (x - k) and (x - k)^2 with k = the example's first row (a
// shift near the data, so the variance does not cancel), accumulated in float over short
// blocks of rows and in double across them; then y = x a_c + b_c. Outputs y, mean [B, G] and
// rstd [B, G] (the backward's residuals).
// Backward: per-channel sums of g and g (x - mean) in one pass, then dx = g p_c + x q_c + o_c
// in a second, where with xhat = (x - mean) r, n = S C / G and per group
//   A = sum_c scale_c sum g,  B = sum_c scale_c sum g xhat:
//   dx = r (g scale - (A + xhat B) / n).
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <mutex>
#include <string>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace stereodiff {
std::mutex& exec_mutex();  // onednn_conv.cc: one OpenMP team at a time on the cores
}

namespace {

using F32 = ffi::Buffer<ffi::F32>;
using F32Out = ffi::ResultBuffer<ffi::F32>;

constexpr int64_t kBlock = 64;  // rows summed in float before the double accumulators

struct Shape {
  int64_t b, s, c;
};

ffi::Error shape_of(ffi::Span<const int64_t> d, int64_t groups, Shape* out) {
  if (d.size() < 2) return ffi::Error(ffi::ErrorCode::kInvalidArgument, "group norm: rank < 2");
  int64_t s = 1;
  for (size_t i = 1; i + 1 < d.size(); ++i) s *= d[i];
  *out = Shape{d[0], s, d[d.size() - 1]};
  if (groups <= 0 || out->c % groups)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument,
                      "group norm: " + std::to_string(out->c) + " channels do not split into " +
                          std::to_string(groups) + " groups");
  return ffi::Error::Success();
}

// Per-channel sums over rows [0, s) of f(row pointer, c) for two quantities, each thread
// over its own range of rows; result: sums[2 * c] (first quantity then second).
template <typename F>
void channel_sums(int64_t s, int64_t c, F f, std::vector<double>* sums) {
  int nt = omp_get_max_threads();
  std::vector<double> part(static_cast<size_t>(nt) * 2 * c, 0.0);
#pragma omp parallel num_threads(nt)
  {
    int t = omp_get_thread_num(), n = omp_get_num_threads();
    int64_t lo = s * t / n, hi = s * (t + 1) / n;
    double* acc = part.data() + static_cast<size_t>(t) * 2 * c;
    std::vector<float> blk(2 * c);
    for (int64_t r0 = lo; r0 < hi; r0 += kBlock) {
      std::fill(blk.begin(), blk.end(), 0.0f);
      int64_t r1 = std::min(hi, r0 + kBlock);
      for (int64_t r = r0; r < r1; ++r) f(r, blk.data(), blk.data() + c);
      for (int64_t j = 0; j < 2 * c; ++j) acc[j] += blk[j];
    }
  }
  sums->assign(2 * c, 0.0);
  for (int t = 0; t < nt; ++t)
    for (int64_t j = 0; j < 2 * c; ++j) (*sums)[j] += part[static_cast<size_t>(t) * 2 * c + j];
}

// out[r, c] = in1[r, c] * p[c] + in2[r, c] * q[c] + o[c] (in2 may be null).
void affine_rows(const float* in1, const float* in2, const float* p, const float* q,
                 const float* o, int64_t s, int64_t c, float* out) {
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < s; ++r) {
    const float* a = in1 + r * c;
    float* y = out + r * c;
    if (in2) {
      const float* b = in2 + r * c;
      for (int64_t j = 0; j < c; ++j) y[j] = a[j] * p[j] + b[j] * q[j] + o[j];
    } else {
      for (int64_t j = 0; j < c; ++j) y[j] = a[j] * p[j] + o[j];
    }
  }
}

ffi::Error Forward(F32 x, F32 scale, F32 bias, F32Out y, F32Out mean, F32Out rstd,
                   int64_t groups, float eps) {
  Shape sh;
  if (auto e = shape_of(x.dimensions(), groups, &sh); e.failure()) return e;
  const int64_t S = sh.s, C = sh.c, cg = C / groups;
  const double n = static_cast<double>(S) * cg;
  const float* xs = x.typed_data();
  const float* sc = scale.typed_data();
  const float* bi = bias.typed_data();
  std::lock_guard<std::mutex> lock(stereodiff::exec_mutex());
  std::vector<double> sums;
  std::vector<float> a(C), b(C), k(C);
  for (int64_t e = 0; e < sh.b; ++e) {
    const float* xe = xs + e * S * C;
    std::copy(xe, xe + C, k.begin());
    const float* kk = k.data();
    channel_sums(S, C, [&](int64_t r, float* s1, float* s2) {
      const float* row = xe + r * C;
      for (int64_t j = 0; j < C; ++j) {
        float d = row[j] - kk[j];
        s1[j] += d;
        s2[j] += d * d;
      }
    }, &sums);
    for (int64_t g = 0; g < groups; ++g) {
      // Sums of x - k per channel give the group's mean; the group's variance about it is
      // sum_c [s2_c - 2 (m - k_c) s1_c + S (m - k_c)^2] / n.
      double m = 0.0;
      for (int64_t j = g * cg; j < (g + 1) * cg; ++j) m += sums[j] + S * static_cast<double>(k[j]);
      m /= n;
      double v = 0.0;
      for (int64_t j = g * cg; j < (g + 1) * cg; ++j) {
        double dk = m - k[j];
        v += sums[C + j] - 2.0 * dk * sums[j] + S * dk * dk;
      }
      v = std::max(v / n, 0.0);
      double r = 1.0 / std::sqrt(v + eps);
      mean->typed_data()[e * groups + g] = static_cast<float>(m);
      rstd->typed_data()[e * groups + g] = static_cast<float>(r);
      for (int64_t j = g * cg; j < (g + 1) * cg; ++j) {
        a[j] = static_cast<float>(r * sc[j]);
        b[j] = static_cast<float>(bi[j] - m * r * sc[j]);
      }
    }
    affine_rows(xe, nullptr, a.data(), nullptr, b.data(), S, C, y->typed_data() + e * S * C);
  }
  return ffi::Error::Success();
}

ffi::Error Backward(F32 x, F32 dy, F32 mean, F32 rstd, F32 scale, F32Out dx, F32Out dscale,
                    F32Out dbias, int64_t groups) {
  Shape sh;
  if (auto e = shape_of(x.dimensions(), groups, &sh); e.failure()) return e;
  const int64_t S = sh.s, C = sh.c, cg = C / groups;
  const double n = static_cast<double>(S) * cg;
  const float* xs = x.typed_data();
  const float* gs = dy.typed_data();
  const float* sc = scale.typed_data();
  std::lock_guard<std::mutex> lock(stereodiff::exec_mutex());
  std::vector<double> sums, dsc(C, 0.0), dbi(C, 0.0);
  std::vector<float> mc(C), p(C), q(C), o(C);
  for (int64_t e = 0; e < sh.b; ++e) {
    const float* xe = xs + e * S * C;
    const float* ge = gs + e * S * C;
    for (int64_t j = 0; j < C; ++j) mc[j] = mean.typed_data()[e * groups + j / cg];
    const float* m = mc.data();
    channel_sums(S, C, [&](int64_t r, float* s1, float* s2) {
      const float* xr = xe + r * C;
      const float* gr = ge + r * C;
      for (int64_t j = 0; j < C; ++j) {
        s1[j] += gr[j];
        s2[j] += gr[j] * (xr[j] - m[j]);
      }
    }, &sums);
    for (int64_t g = 0; g < groups; ++g) {
      double r = rstd.typed_data()[e * groups + g];
      double A = 0.0, B = 0.0;
      for (int64_t j = g * cg; j < (g + 1) * cg; ++j) {
        double sgx = r * sums[C + j];  // sum g xhat
        A += sc[j] * sums[j];
        B += sc[j] * sgx;
        dbi[j] += sums[j];
        dsc[j] += sgx;
      }
      // dx = r scale g - r A / n - r B / n (x - mean) r
      double qx = -r * r * B / n;
      for (int64_t j = g * cg; j < (g + 1) * cg; ++j) {
        p[j] = static_cast<float>(r * sc[j]);
        q[j] = static_cast<float>(qx);
        o[j] = static_cast<float>(-r * A / n - qx * m[j]);
      }
    }
    affine_rows(ge, xe, p.data(), q.data(), o.data(), S, C, dx->typed_data() + e * S * C);
  }
  for (int64_t j = 0; j < C; ++j) {
    dscale->typed_data()[j] = static_cast<float>(dsc[j]);
    dbias->typed_data()[j] = static_cast<float>(dbi[j]);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(SdGroupNormForward, Forward,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Attr<int64_t>("groups")
                                  .Attr<float>("eps"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(SdGroupNormBackward, Backward,
                              ffi::Ffi::Bind()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Arg<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Ret<F32>()
                                  .Attr<int64_t>("groups"));

// Float32 convolutions through oneDNN as XLA FFI custom calls on the CPU (stereodiff_jax.runtime.onednn).
//
// Activations are NDHWC ([N, D, H, W, C], a 2-D conv is D = 1 with a depth-1 kernel) and
// kernels DHWIO ([KD, KH, KW, C, O]), the layouts JAX already holds, so nothing is transposed
// on the way in. Three calls, one per oneDNN primitive: the forward, the gradient with
// respect to the input (backward data) and the gradient with respect to the kernel (backward
// weights). Padding on the left of each axis is an attribute; the right padding is what
// makes the output size floor((i + 2 p - k) / s) + 1, as PyTorch computes it.
//
// Primitives are built once per shape and kept. Executions are serialised: each one already
// runs on every core through oneDNN's OpenMP threads, and the library's scratchpad is shared
// between primitives unless it is allocated per primitive, which we do ("user" mode).
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using tag = dnnl::memory::format_tag;
using dt = dnnl::memory::data_type;
using dims = dnnl::memory::dims;

namespace {

enum Kind { kForward = 0, kBackwardData = 1, kBackwardWeights = 2 };

// The engine and the plans live until the process ends and are never destroyed, so no
// primitive outlives its engine in the static destructors at exit.
dnnl::engine& engine() {
  static dnnl::engine* e = new dnnl::engine(dnnl::engine::kind::cpu, 0);
  return *e;
}

struct Key {
  int kind;
  int64_t n, c, d, h, w, o, kd, kh, kw, sd, sh, sw, pd, ph, pw;
  auto tie() const { return std::tie(kind, n, c, d, h, w, o, kd, kh, kw, sd, sh, sw, pd, ph, pw); }
  bool operator<(const Key& k) const { return tie() < k.tie(); }
};

struct Geometry {
  dims src, wts, dst, strides, pad_l, pad_r;
};

Geometry geometry(const Key& k) {
  int64_t in[3] = {k.d, k.h, k.w}, ker[3] = {k.kd, k.kh, k.kw};
  int64_t s[3] = {k.sd, k.sh, k.sw}, p[3] = {k.pd, k.ph, k.pw};
  Geometry g;
  g.src = {k.n, k.c, k.d, k.h, k.w};
  g.wts = {k.o, k.c, k.kd, k.kh, k.kw};
  g.dst = {k.n, k.o};
  for (int i = 0; i < 3; ++i) {
    int64_t out = (in[i] + 2 * p[i] - ker[i]) / s[i] + 1;
    g.dst.push_back(out);
    g.strides.push_back(s[i]);
    g.pad_l.push_back(p[i]);
    g.pad_r.push_back((out - 1) * s[i] + ker[i] - in[i] - p[i]);
  }
  return g;
}

struct Plan {
  dnnl::primitive prim;
  dnnl::memory::desc src, dst, user_wts, prim_wts;
  std::unique_ptr<dnnl::reorder> wts_in, wts_out;  // DHWIO <-> the primitive's layout
  dnnl::memory scratch, wts_buf;
};

std::mutex plan_mu, exec_mu;

std::map<Key, std::unique_ptr<Plan>>& plans() {
  static auto* m = new std::map<Key, std::unique_ptr<Plan>>();
  return *m;
}

Plan* plan_for(const Key& k) {
  std::lock_guard<std::mutex> lock(plan_mu);
  auto it = plans().find(k);
  if (it != plans().end()) return it->second.get();
  Geometry g = geometry(k);
  auto& e = engine();
  auto p = std::make_unique<Plan>();
  p->src = dnnl::memory::desc(g.src, dt::f32, tag::ndhwc);
  p->dst = dnnl::memory::desc(g.dst, dt::f32, tag::ndhwc);
  p->user_wts = dnnl::memory::desc(g.wts, dt::f32, tag::dhwio);
  dnnl::memory::desc any_wts(g.wts, dt::f32, tag::any);
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  dnnl::convolution_forward::primitive_desc fwd(
      e, dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct, p->src,
      any_wts, p->dst, g.strides, g.pad_l, g.pad_r, attr);
  dnnl::memory::desc scratch_md;
  if (k.kind == kForward) {
    p->prim = dnnl::convolution_forward(fwd);
    p->prim_wts = fwd.weights_desc();
    scratch_md = fwd.scratchpad_desc();
  } else if (k.kind == kBackwardData) {
    dnnl::convolution_backward_data::primitive_desc bd(
        e, dnnl::algorithm::convolution_direct, p->src, any_wts, p->dst, g.strides, g.pad_l,
        g.pad_r, fwd, attr);
    p->prim = dnnl::convolution_backward_data(bd);
    p->prim_wts = bd.weights_desc();
    scratch_md = bd.scratchpad_desc();
  } else {
    dnnl::convolution_backward_weights::primitive_desc bw(
        e, dnnl::algorithm::convolution_direct, p->src, any_wts, p->dst, g.strides, g.pad_l,
        g.pad_r, fwd, attr);
    p->prim = dnnl::convolution_backward_weights(bw);
    p->prim_wts = bw.diff_weights_desc();
    scratch_md = bw.scratchpad_desc();
  }
  p->scratch = dnnl::memory(scratch_md, e);
  if (!(p->prim_wts == p->user_wts)) {
    p->wts_buf = dnnl::memory(p->prim_wts, e);
    if (k.kind == kBackwardWeights)
      p->wts_out = std::make_unique<dnnl::reorder>(
          dnnl::reorder::primitive_desc(e, p->prim_wts, e, p->user_wts));
    else
      p->wts_in = std::make_unique<dnnl::reorder>(
          dnnl::reorder::primitive_desc(e, p->user_wts, e, p->prim_wts));
  }
  return plans().emplace(k, std::move(p)).first->second.get();
}

// x: [N, D, H, W, C] (the forward's input), w: [KD, KH, KW, C, O].
Key make_key(int kind, ffi::Span<const int64_t> x, ffi::Span<const int64_t> w, int64_t sd,
             int64_t sh, int64_t sw, int64_t pd, int64_t ph, int64_t pw) {
  return Key{kind, x[0], x[4], x[1], x[2], x[3], w[4], w[0], w[1], w[2],
             sd,   sh,   sw,   pd,   ph,   pw};
}

// src / wts / dst: the forward's input, kernel and output (or their gradients).
ffi::Error execute(const Key& k, void* src, void* wts, void* dst) {
  try {
    Plan* p = plan_for(k);
    auto& e = engine();
    std::lock_guard<std::mutex> lock(exec_mu);
    dnnl::stream s(e);
    dnnl::memory src_m(p->src, e, src), dst_m(p->dst, e, dst), user_w(p->user_wts, e, wts);
    dnnl::memory w = p->wts_buf ? p->wts_buf : user_w;
    if (p->wts_in) p->wts_in->execute(s, user_w, w);
    if (k.kind == kForward)
      p->prim.execute(s, {{DNNL_ARG_SRC, src_m}, {DNNL_ARG_WEIGHTS, w},
                          {DNNL_ARG_DST, dst_m}, {DNNL_ARG_SCRATCHPAD, p->scratch}});
    else if (k.kind == kBackwardData)
      p->prim.execute(s, {{DNNL_ARG_DIFF_SRC, src_m}, {DNNL_ARG_WEIGHTS, w},
                          {DNNL_ARG_DIFF_DST, dst_m}, {DNNL_ARG_SCRATCHPAD, p->scratch}});
    else
      p->prim.execute(s, {{DNNL_ARG_SRC, src_m}, {DNNL_ARG_DIFF_WEIGHTS, w},
                          {DNNL_ARG_DIFF_DST, dst_m}, {DNNL_ARG_SCRATCHPAD, p->scratch}});
    if (p->wts_out) p->wts_out->execute(s, w, user_w);
    s.wait();
  } catch (const dnnl::error& err) {
    return ffi::Error(ffi::ErrorCode::kInternal, std::string("oneDNN convolution: ") + err.what());
  }
  return ffi::Error::Success();
}

using F32 = ffi::Buffer<ffi::F32>;
using F32Out = ffi::ResultBuffer<ffi::F32>;

ffi::Error Forward(F32 x, F32 w, F32Out y, int64_t sd, int64_t sh, int64_t sw, int64_t pd,
                   int64_t ph, int64_t pw) {
  Key k = make_key(kForward, x.dimensions(), w.dimensions(), sd, sh, sw, pd, ph, pw);
  return execute(k, x.untyped_data(), w.untyped_data(), y->untyped_data());
}

ffi::Error BackwardData(F32 g, F32 w, F32Out dx, int64_t sd, int64_t sh, int64_t sw,
                        int64_t pd, int64_t ph, int64_t pw) {
  Key k = make_key(kBackwardData, dx->dimensions(), w.dimensions(), sd, sh, sw, pd, ph, pw);
  return execute(k, dx->untyped_data(), w.untyped_data(), g.untyped_data());
}

ffi::Error BackwardWeights(F32 x, F32 g, F32Out dw, int64_t sd, int64_t sh, int64_t sw,
                           int64_t pd, int64_t ph, int64_t pw) {
  Key k = make_key(kBackwardWeights, x.dimensions(), dw->dimensions(), sd, sh, sw, pd, ph, pw);
  return execute(k, x.untyped_data(), dw->untyped_data(), g.untyped_data());
}

}  // namespace

#define SD_CONV_BINDING                                                                    \
  ffi::Ffi::Bind().Arg<F32>().Arg<F32>().Ret<F32>().Attr<int64_t>("sd").Attr<int64_t>("sh") \
      .Attr<int64_t>("sw").Attr<int64_t>("pd").Attr<int64_t>("ph").Attr<int64_t>("pw")

XLA_FFI_DEFINE_HANDLER_SYMBOL(SdConvForward, Forward, SD_CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(SdConvBackwardData, BackwardData, SD_CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(SdConvBackwardWeights, BackwardWeights, SD_CONV_BINDING);

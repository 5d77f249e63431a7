// XLA FFI handlers: a 2-D convolution (float32, NHWC / HWIO) and its two gradients through
// oneDNN's convolution primitives on CPU. Built and loaded by raumvo_jax/nets/onednn/_build.py;
// used by raumvo_jax/nets/onednn/_conv.py.
//
// Why: on the ResNet18 shapes of raumvo-jax, oneDNN's forward convolutions and both gradients
// are faster on CPU than XLA CPU's (measured in docs/notes/issue-7.md and issue-14-nets.md,
// benchmarks/bench_conv_onednn.py); XLA's input gradient also transposes every kernel first.
//
//   RaumvoConvForward:     y  = conv(x, w)         x (N,H,W,Ci), w (KH,KW,Ci,Co) -> y (N,Ho,Wo,Co)
//   RaumvoConvWeightGrad:  dw = d/dw <dy, conv>    x, dy (N,Ho,Wo,Co)            -> dw (KH,KW,Ci,Co)
//   RaumvoConvInputGrad:   dx = d/dx <dy, conv>    dy, w                         -> dx (N,H,W,Ci)
// Attributes (int64): stride_h, stride_w and the zero padding of x, pad_top, pad_bottom,
// pad_left, pad_right (>= 0, may be asymmetric). No dilation, one feature group.
//
// The forward pass and the input gradient take and give the data (x, y, dx, dy) in NHWC as XLA
// holds it; oneDNN picks the kernel's layout (format_tag::any), and the kernel is reordered to it
// and back. Why: with NHWC data oneDNN 3.2 runs its brgemm kernels with no reorder of the data,
// which is faster than its blocked layouts (nChw16c) plus a reorder of each input and output per
// call. The kernel gradient lets oneDNN pick the data layouts too: its NHWC kernel gradient
// (jit:avx512_core) corrupted the heap with two OpenMP threads on small channel counts
// (tests/test_nets_conv.py's tiny network, "double free or corruption"; fine with one thread),
// so it must not be used.
// A plan (primitive + reorders) is cached per kind, shape and attributes: creating one costs more
// than a small convolution. Every primitive takes its scratchpad from the caller
// (scratchpad_mode::user), one per execution: the library's scratchpad is kept per thread and
// sized by the primitives created on that thread, while XLA runs a cached plan on any of its
// threads (docs/notes/issue-25-onednn.md). oneDNN's threads follow OpenMP (OMP_NUM_THREADS,
// else the CPUs of the process's affinity mask).

#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

enum Kind : int64_t { kForward = 0, kWeightGrad = 1, kInputGrad = 2 };

// kind, N, H, W, Ci, Ho, Wo, Co, KH, KW, stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right
using Key = std::tuple<int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t,
                       int64_t, int64_t, int64_t, int64_t, int64_t, int64_t>;

// Two inputs and one output, each with the caller's layout (user) and the primitive's.
struct Plan {
  dnnl::primitive primitive;
  dnnl::memory::desc scratchpad;  // the primitive's (empty: none)
  std::array<int, 3> args;  // DNNL_ARG_* of input 0, input 1, output
  std::array<dnnl::memory::desc, 3> user, internal;
  std::array<dnnl::reorder, 3> reorder;  // user -> internal for inputs, internal -> user for the output
  std::array<dnnl::memory::desc, 3> reorder_scratchpad;
};

dnnl::primitive_attr UserScratchpad() {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return attr;
}

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

std::mutex cache_mutex;
std::map<Key, std::shared_ptr<const Plan>> cache;

std::shared_ptr<const Plan> MakePlan(const Key& key) {
  const auto [kind, n, h, w, ci, ho, wo, co, kh, kw, sh, sw, pt, pb, pl, pr] = key;
  using tag = dnnl::memory::format_tag;
  using dt = dnnl::memory::data_type;
  // oneDNN's logical order is N C H W for data and O I H W for weights, whatever the layout.
  const dnnl::memory::dims x_dims = {n, ci, h, w}, y_dims = {n, co, ho, wo}, w_dims = {co, ci, kh, kw};
  const dnnl::memory::dims strides = {sh, sw}, pad_l = {pt, pl}, pad_r = {pb, pr};
  const dnnl::memory::desc x_user(x_dims, dt::f32, tag::nhwc), y_user(y_dims, dt::f32, tag::nhwc),
      w_user(w_dims, dt::f32, tag::hwio);
  const dnnl::memory::desc w_any(w_dims, dt::f32, tag::any);
  // NHWC data for the forward pass and the input gradient, oneDNN's choice for the kernel gradient
  // (see the top of the file).
  const bool plain_data = kind != kWeightGrad;
  const dnnl::memory::desc x_any = plain_data ? x_user : dnnl::memory::desc(x_dims, dt::f32, tag::any);
  const dnnl::memory::desc y_any = plain_data ? y_user : dnnl::memory::desc(y_dims, dt::f32, tag::any);
  const dnnl::engine& e = Engine();
  const dnnl::primitive_attr attr = UserScratchpad();
  // The gradients' primitives need the forward one as a hint (for their layout choice).
  const dnnl::convolution_forward::primitive_desc fwd(e, dnnl::prop_kind::forward_training,
                                                      dnnl::algorithm::convolution_direct, x_any, w_any, y_any,
                                                      strides, pad_l, pad_r, attr);
  auto plan = std::make_shared<Plan>();
  if (kind == kForward) {
    plan->primitive = dnnl::convolution_forward(fwd);
    plan->scratchpad = fwd.scratchpad_desc();
    plan->args = {DNNL_ARG_SRC, DNNL_ARG_WEIGHTS, DNNL_ARG_DST};
    plan->user = {x_user, w_user, y_user};
    plan->internal = {fwd.src_desc(), fwd.weights_desc(), fwd.dst_desc()};
  } else if (kind == kInputGrad) {
    const dnnl::convolution_backward_data::primitive_desc pd(e, dnnl::algorithm::convolution_direct, x_any, w_any,
                                                             y_any, strides, pad_l, pad_r, fwd, attr);
    plan->primitive = dnnl::convolution_backward_data(pd);
    plan->scratchpad = pd.scratchpad_desc();
    plan->args = {DNNL_ARG_DIFF_DST, DNNL_ARG_WEIGHTS, DNNL_ARG_DIFF_SRC};
    plan->user = {y_user, w_user, x_user};
    plan->internal = {pd.diff_dst_desc(), pd.weights_desc(), pd.diff_src_desc()};
  } else {
    const dnnl::convolution_backward_weights::primitive_desc pd(e, dnnl::algorithm::convolution_direct, x_any,
                                                                w_any, y_any, strides, pad_l, pad_r, fwd, attr);
    plan->primitive = dnnl::convolution_backward_weights(pd);
    plan->scratchpad = pd.scratchpad_desc();
    plan->args = {DNNL_ARG_SRC, DNNL_ARG_DIFF_DST, DNNL_ARG_DIFF_WEIGHTS};
    plan->user = {x_user, y_user, w_user};
    plan->internal = {pd.src_desc(), pd.diff_dst_desc(), pd.diff_weights_desc()};
  }
  for (int i = 0; i < 3; ++i) {
    if (plan->internal[i] == plan->user[i]) continue;
    const dnnl::reorder::primitive_desc pd = i < 2 ? dnnl::reorder::primitive_desc(e, plan->user[i], e, plan->internal[i], attr)
                                                   : dnnl::reorder::primitive_desc(e, plan->internal[i], e, plan->user[i], attr);
    plan->reorder[i] = dnnl::reorder(pd);
    plan->reorder_scratchpad[i] = pd.scratchpad_desc();
  }
  return plan;
}

// x (N,H,W,Ci), y (N,Ho,Wo,Co), w (KH,KW,Ci,Co) dimensions, checked for one convolution.
ffi::Error Run(Kind kind, ffi::Span<const int64_t> xd, ffi::Span<const int64_t> yd, ffi::Span<const int64_t> wd,
               void* in0, void* in1, void* out, int64_t stride_h, int64_t stride_w, int64_t pad_top,
               int64_t pad_bottom, int64_t pad_left, int64_t pad_right) {
  if (xd.size() != 4 || yd.size() != 4 || wd.size() != 4)
    return ffi::Error::InvalidArgument("conv_onednn: every operand must have rank 4");
  if (xd[0] != yd[0] || xd[3] != wd[2] || yd[3] != wd[3])
    return ffi::Error::InvalidArgument(
        "conv_onednn: inconsistent shapes of x (N,H,W,Ci), y (N,Ho,Wo,Co), w (KH,KW,Ci,Co)");
  if (stride_h < 1 || stride_w < 1 || pad_top < 0 || pad_bottom < 0 || pad_left < 0 || pad_right < 0)
    return ffi::Error::InvalidArgument("conv_onednn: strides must be >= 1 and paddings >= 0");
  if (xd[1] + pad_top + pad_bottom < wd[0] || xd[2] + pad_left + pad_right < wd[1] ||
      (xd[1] + pad_top + pad_bottom - wd[0]) / stride_h + 1 != yd[1] ||
      (xd[2] + pad_left + pad_right - wd[1]) / stride_w + 1 != yd[2])
    return ffi::Error::InvalidArgument("conv_onednn: the output's spatial size does not match x, kernel, strides, padding");
  const Key key{kind, xd[0], xd[1], xd[2], xd[3], yd[1], yd[2], yd[3], wd[0], wd[1],
                stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right};
  try {
    std::shared_ptr<const Plan> plan;
    {
      std::lock_guard<std::mutex> lock(cache_mutex);
      auto it = cache.find(key);
      if (it == cache.end()) it = cache.emplace(key, MakePlan(key)).first;
      plan = it->second;
    }
    dnnl::engine& engine = Engine();
    dnnl::stream stream(engine);
    void* data[3] = {in0, in1, out};
    std::array<dnnl::memory, 3> user, internal;
    const auto reorder = [&](int i, const dnnl::memory& from, const dnnl::memory& to) {
      plan->reorder[i].execute(stream, {{DNNL_ARG_FROM, from}, {DNNL_ARG_TO, to},
                                        {DNNL_ARG_SCRATCHPAD, dnnl::memory(plan->reorder_scratchpad[i], engine)}});
    };
    for (int i = 0; i < 3; ++i) {
      user[i] = dnnl::memory(plan->user[i], engine, data[i]);
      internal[i] = plan->reorder[i] ? dnnl::memory(plan->internal[i], engine) : user[i];
      if (i < 2 && plan->reorder[i]) reorder(i, user[i], internal[i]);
    }
    // Allocated here, per execution: nothing of a primitive's working memory is shared between
    // the threads XLA runs the custom calls on.
    const dnnl::memory scratchpad(plan->scratchpad, engine);
    plan->primitive.execute(stream, {{plan->args[0], internal[0]}, {plan->args[1], internal[1]},
                                     {plan->args[2], internal[2]}, {DNNL_ARG_SCRATCHPAD, scratchpad}});
    if (plan->reorder[2]) reorder(2, internal[2], user[2]);
    stream.wait();
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("conv_onednn: oneDNN: ") + e.what());
  }
  return ffi::Error::Success();
}

using F32 = ffi::Buffer<ffi::F32>;

ffi::Error Forward(F32 x, F32 w, ffi::ResultBuffer<ffi::F32> y, int64_t sh, int64_t sw, int64_t pt, int64_t pb,
                   int64_t pl, int64_t pr) {
  return Run(kForward, x.dimensions(), y->dimensions(), w.dimensions(), x.untyped_data(), w.untyped_data(),
             y->untyped_data(), sh, sw, pt, pb, pl, pr);
}

ffi::Error WeightGrad(F32 x, F32 dy, ffi::ResultBuffer<ffi::F32> dw, int64_t sh, int64_t sw, int64_t pt, int64_t pb,
                      int64_t pl, int64_t pr) {
  return Run(kWeightGrad, x.dimensions(), dy.dimensions(), dw->dimensions(), x.untyped_data(), dy.untyped_data(),
             dw->untyped_data(), sh, sw, pt, pb, pl, pr);
}

ffi::Error InputGrad(F32 dy, F32 w, ffi::ResultBuffer<ffi::F32> dx, int64_t sh, int64_t sw, int64_t pt, int64_t pb,
                     int64_t pl, int64_t pr) {
  return Run(kInputGrad, dx->dimensions(), dy.dimensions(), w.dimensions(), dy.untyped_data(), w.untyped_data(),
             dx->untyped_data(), sh, sw, pt, pb, pl, pr);
}

auto Binding() {
  return ffi::Ffi::Bind()
      .Arg<F32>()
      .Arg<F32>()
      .Ret<F32>()
      .Attr<int64_t>("stride_h")
      .Attr<int64_t>("stride_w")
      .Attr<int64_t>("pad_top")
      .Attr<int64_t>("pad_bottom")
      .Attr<int64_t>("pad_left")
      .Attr<int64_t>("pad_right");
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RaumvoConvForward, Forward, Binding());
XLA_FFI_DEFINE_HANDLER_SYMBOL(RaumvoConvWeightGrad, WeightGrad, Binding());
XLA_FFI_DEFINE_HANDLER_SYMBOL(RaumvoConvInputGrad, InputGrad, Binding());

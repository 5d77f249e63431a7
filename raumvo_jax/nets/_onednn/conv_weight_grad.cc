// XLA FFI handler: the kernel gradient of a 2-D convolution through oneDNN's
// convolution_backward_weights primitive (CPU, float32). Built and loaded by
// raumvo_jax/nets/_onednn/__init__.py; used by raumvo_jax/nets/conv.py.
//
// Why: XLA CPU's own kernel-gradient convolutions run at 13-47 GFLOP/s on the
// ResNet18 shapes of raumvo-jax, oneDNN's at 40-150 (docs/notes/issue-7.md).
//
//   dw = conv_weight_grad(x, dy)
//   x  (N, H, W, Ci)    float32, NHWC: the convolution's input
//   dy (N, Ho, Wo, Co)  float32, NHWC: the gradient of its output
//   dw (KH, KW, Ci, Co) float32, HWIO: the gradient of its kernel
// Attributes (int64): stride_h, stride_w and the zero padding of x, pad_top,
// pad_bottom, pad_left, pad_right (>= 0, may be asymmetric). The kernel size is
// the result's shape; no dilation, one feature group.
//
// oneDNN picks its own memory layouts (format_tag::any): on NHWC as it is, the
// primitive was 3-5x slower for the decoder's few-channel layers (measured).
// The inputs are reordered into those layouts and the result back to HWIO.
// A plan (primitive + reorders) is cached per shape and attributes: creating
// one costs more than a small convolution. oneDNN's threads follow OpenMP
// (OMP_NUM_THREADS, else the CPUs of the process's affinity mask).

#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>
#include <unordered_map>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// N, H, W, Ci, Ho, Wo, Co, KH, KW, stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right
using Key = std::tuple<int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t,
                       int64_t, int64_t, int64_t, int64_t, int64_t, int64_t>;

struct Plan {
  dnnl::convolution_backward_weights primitive;
  dnnl::memory::desc user_src, user_diff_dst, user_diff_weights;  // NHWC, NHWC, HWIO
  dnnl::memory::desc src, diff_dst, diff_weights;                 // the primitive's layouts
  dnnl::reorder src_in, diff_dst_in, diff_weights_out;            // empty where the layouts agree
};

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

std::mutex cache_mutex;
std::map<Key, std::shared_ptr<const Plan>> cache;

std::shared_ptr<const Plan> MakePlan(const Key& key) {
  const auto [n, h, w, ci, ho, wo, co, kh, kw, sh, sw, pt, pb, pl, pr] = key;
  using tag = dnnl::memory::format_tag;
  using dt = dnnl::memory::data_type;
  // oneDNN's logical order is N C H W for data and O I H W for weights, whatever the layout.
  const dnnl::memory::dims src_dims = {n, ci, h, w}, dst_dims = {n, co, ho, wo}, wei_dims = {co, ci, kh, kw};
  const dnnl::memory::dims strides = {sh, sw}, pad_l = {pt, pl}, pad_r = {pb, pr};
  auto plan = std::make_shared<Plan>();
  plan->user_src = dnnl::memory::desc(src_dims, dt::f32, tag::nhwc);
  plan->user_diff_dst = dnnl::memory::desc(dst_dims, dt::f32, tag::nhwc);
  plan->user_diff_weights = dnnl::memory::desc(wei_dims, dt::f32, tag::hwio);
  const dnnl::memory::desc src_any(src_dims, dt::f32, tag::any), dst_any(dst_dims, dt::f32, tag::any),
      wei_any(wei_dims, dt::f32, tag::any);
  // The backward primitive needs a forward one as a hint (for its layout choice).
  const dnnl::convolution_forward::primitive_desc hint(
      Engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct, src_any, wei_any, dst_any,
      strides, pad_l, pad_r);
  const dnnl::convolution_backward_weights::primitive_desc pd(
      Engine(), dnnl::algorithm::convolution_direct, src_any, wei_any, dst_any, strides, pad_l, pad_r, hint);
  plan->src = pd.src_desc();
  plan->diff_dst = pd.diff_dst_desc();
  plan->diff_weights = pd.diff_weights_desc();
  plan->primitive = dnnl::convolution_backward_weights(pd);
  const dnnl::engine& e = Engine();
  if (plan->src != plan->user_src)
    plan->src_in = dnnl::reorder(dnnl::reorder::primitive_desc(e, plan->user_src, e, plan->src));
  if (plan->diff_dst != plan->user_diff_dst)
    plan->diff_dst_in = dnnl::reorder(dnnl::reorder::primitive_desc(e, plan->user_diff_dst, e, plan->diff_dst));
  if (plan->diff_weights != plan->user_diff_weights)
    plan->diff_weights_out =
        dnnl::reorder(dnnl::reorder::primitive_desc(e, plan->diff_weights, e, plan->user_diff_weights));
  return plan;
}

// The memory of `user` in the primitive's layout `desc`: `user` itself, or a reordered copy.
dnnl::memory InLayout(dnnl::memory user, const dnnl::memory::desc& desc, const dnnl::reorder& reorder,
                      dnnl::stream& stream) {
  if (!reorder) return user;
  dnnl::memory out(desc, Engine());
  reorder.execute(stream, user, out);
  return out;
}

ffi::Error ConvWeightGradImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> dy, ffi::ResultBuffer<ffi::F32> dw,
                              int64_t stride_h, int64_t stride_w, int64_t pad_top, int64_t pad_bottom,
                              int64_t pad_left, int64_t pad_right) {
  const auto xd = x.dimensions(), dyd = dy.dimensions(), dwd = dw->dimensions();
  if (xd.size() != 4 || dyd.size() != 4 || dwd.size() != 4)
    return ffi::Error::InvalidArgument("conv_weight_grad: x, dy and dw must have rank 4");
  if (xd[0] != dyd[0] || xd[3] != dwd[2] || dyd[3] != dwd[3])
    return ffi::Error::InvalidArgument(
        "conv_weight_grad: inconsistent shapes of x (N,H,W,Ci), dy (N,Ho,Wo,Co), dw (KH,KW,Ci,Co)");
  if (stride_h < 1 || stride_w < 1 || pad_top < 0 || pad_bottom < 0 || pad_left < 0 || pad_right < 0)
    return ffi::Error::InvalidArgument("conv_weight_grad: strides must be >= 1 and paddings >= 0");
  if (xd[1] + pad_top + pad_bottom < dwd[0] || xd[2] + pad_left + pad_right < dwd[1] ||
      (xd[1] + pad_top + pad_bottom - dwd[0]) / stride_h + 1 != dyd[1] ||
      (xd[2] + pad_left + pad_right - dwd[1]) / stride_w + 1 != dyd[2])
    return ffi::Error::InvalidArgument("conv_weight_grad: dy's spatial size does not match x, kernel, strides, padding");
  const Key key{xd[0], xd[1], xd[2], xd[3], dyd[1], dyd[2], dyd[3], dwd[0], dwd[1],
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
    dnnl::memory user_src(plan->user_src, engine, x.untyped_data());
    dnnl::memory user_diff_dst(plan->user_diff_dst, engine, dy.untyped_data());
    dnnl::memory user_diff_weights(plan->user_diff_weights, engine, dw->untyped_data());
    dnnl::memory src = InLayout(user_src, plan->src, plan->src_in, stream);
    dnnl::memory diff_dst = InLayout(user_diff_dst, plan->diff_dst, plan->diff_dst_in, stream);
    dnnl::memory diff_weights =
        plan->diff_weights_out ? dnnl::memory(plan->diff_weights, engine) : user_diff_weights;
    plan->primitive.execute(stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, diff_dst},
                                     {DNNL_ARG_DIFF_WEIGHTS, diff_weights}});
    if (plan->diff_weights_out) plan->diff_weights_out.execute(stream, diff_weights, user_diff_weights);
    stream.wait();
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("conv_weight_grad: oneDNN: ") + e.what());
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(RaumvoConvWeightGrad, ConvWeightGradImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()  // x
                                  .Arg<ffi::Buffer<ffi::F32>>()  // dy
                                  .Ret<ffi::Buffer<ffi::F32>>()  // dw
                                  .Attr<int64_t>("stride_h")
                                  .Attr<int64_t>("stride_w")
                                  .Attr<int64_t>("pad_top")
                                  .Attr<int64_t>("pad_bottom")
                                  .Attr<int64_t>("pad_left")
                                  .Attr<int64_t>("pad_right"));

// Spike (issue 13): a bfloat16 2D convolution for XLA's CPU backend through oneDNN, to reach AMX, which
// XLA's own CPU convolutions do not use.
//
// One FFI handler, three operations (attribute `op`), all NHWC activations, HWIO weights, bfloat16 in and
// out (oneDNN accumulates in float32), stride 1, SAME padding for odd square kernels:
//   op 0 forward:          a = x (N,H,W,C),  b = w (K,K,C,O)  -> y  (N,H,W,O)
//   op 1 backward data:    a = dy (N,H,W,O), b = w (K,K,C,O)  -> dx (N,H,W,C)
//   op 2 backward weights: a = x (N,H,W,C),  b = dy (N,H,W,O) -> dw (K,K,C,O)
// `any_layout` 0 makes oneDNN work on the caller's layouts as they are; 1 lets it pick its own
// (format_tag::any) and reorders to and from them around the primitive, which is what oneDNN wants for
// speed (its AMX kernels take blocked weights).
//
// Primitives (and reorders) are built once per (op, shape, any_layout) and cached: building a
// primitive_desc walks oneDNN's implementation list, which costs far more than a small convolution.
// Built by experiments/spike_onednn/bench_conv.py against a oneDNN prefix and jax.ffi.include_dir().

#include <algorithm>
#include <array>
#include <map>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <tuple>
#include <unordered_map>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using tag = memory::format_tag;
// Aliases, because a comma inside a template argument would split the handler macro's arguments.
using Bf16 = ffi::Buffer<ffi::BF16, 4>;
using Bf16Result = ffi::ResultBuffer<ffi::BF16, 4>;

namespace {

dnnl::engine& cpu_engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

// What one call runs: the convolution and, when it wants other layouts than the caller's, reorders for
// its two inputs (before) and its output (after). Index 0, 1: inputs a, b; 2: the output.
struct Plan {
  dnnl::primitive conv;
  std::array<int, 3> arg;                // oneDNN argument ids of a, b and the output
  std::array<memory::desc, 3> user, lib;  // caller's layouts, primitive's layouts
  std::array<std::optional<dnnl::reorder>, 3> reorder;
};

using Key = std::tuple<int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t>;

std::unique_ptr<Plan> make_plan(int64_t op, int64_t n, int64_t h, int64_t w, int64_t c, int64_t o, int64_t k,
                                bool any) {
  auto& eng = cpu_engine();
  const auto bf16 = memory::data_type::bf16;
  const memory::desc src({n, c, h, w}, bf16, tag::nhwc), wei({o, c, k, k}, bf16, tag::hwio),
      dst({n, o, h, w}, bf16, tag::nhwc);
  auto pick = [&](const memory::desc& d) { return any ? memory::desc(d.get_dims(), bf16, tag::any) : d; };
  const memory::dims stride{1, 1}, pad{(k - 1) / 2, (k - 1) / 2};
  const auto alg = dnnl::algorithm::convolution_direct;
  // The backward primitives need the forward one as a hint.
  dnnl::convolution_forward::primitive_desc fwd(eng, dnnl::prop_kind::forward_training, alg, pick(src),
                                                pick(wei), pick(dst), stride, pad, pad);
  auto plan = std::make_unique<Plan>();
  if (op == 0) {
    plan->conv = dnnl::convolution_forward(fwd);
    plan->arg = {DNNL_ARG_SRC, DNNL_ARG_WEIGHTS, DNNL_ARG_DST};
    plan->user = {src, wei, dst};
    plan->lib = {fwd.src_desc(), fwd.weights_desc(), fwd.dst_desc()};
  } else if (op == 1) {
    dnnl::convolution_backward_data::primitive_desc pd(eng, alg, pick(src), pick(wei), pick(dst), stride,
                                                       pad, pad, fwd);
    plan->conv = dnnl::convolution_backward_data(pd);
    plan->arg = {DNNL_ARG_DIFF_DST, DNNL_ARG_WEIGHTS, DNNL_ARG_DIFF_SRC};
    plan->user = {dst, wei, src};
    plan->lib = {pd.diff_dst_desc(), pd.weights_desc(), pd.diff_src_desc()};
  } else {
    dnnl::convolution_backward_weights::primitive_desc pd(eng, alg, pick(src), pick(wei), pick(dst), stride,
                                                          pad, pad, fwd);
    plan->conv = dnnl::convolution_backward_weights(pd);
    plan->arg = {DNNL_ARG_SRC, DNNL_ARG_DIFF_DST, DNNL_ARG_DIFF_WEIGHTS};
    plan->user = {src, dst, wei};
    plan->lib = {pd.src_desc(), pd.diff_dst_desc(), pd.diff_weights_desc()};
  }
  for (int i = 0; i < 3; ++i) {
    if (plan->lib[i] == plan->user[i]) continue;
    const bool in = i < 2;
    plan->reorder[i] = in ? dnnl::reorder::primitive_desc(eng, plan->user[i], eng, plan->lib[i])
                          : dnnl::reorder::primitive_desc(eng, plan->lib[i], eng, plan->user[i]);
  }
  return plan;
}

Plan& plan_for(int64_t op, int64_t n, int64_t h, int64_t w, int64_t c, int64_t o, int64_t k, bool any) {
  static std::mutex mutex;
  static std::map<Key, std::unique_ptr<Plan>> cache;
  std::lock_guard<std::mutex> lock(mutex);
  auto& slot = cache[Key{op, n, h, w, c, o, k, any}];
  if (!slot) slot = make_plan(op, n, h, w, c, o, k, any);
  return *slot;
}

ffi::Error conv_impl(Bf16 a, Bf16 b, Bf16Result out, int64_t op, int64_t any_layout) {
  // N, H, W from whichever operand is an activation; C, O, K from the weights (or the weight gradient).
  const auto da = a.dimensions(), dout = out->dimensions();
  const auto dw = op == 2 ? dout : b.dimensions();
  const int64_t n = da[0], h = da[1], w = da[2], k = dw[0], c = dw[2], o = dw[3];
  if (op < 0 || op > 2) return ffi::Error::InvalidArgument("op must be 0, 1 or 2");
  if (dw[1] != k || k % 2 == 0) return ffi::Error::InvalidArgument("kernel must be square with odd size");
  // oneDNN trusts the descriptors, so check that the three buffers agree (see the table at the top).
  using Dims = std::array<int64_t, 4>;
  const Dims x{n, h, w, c}, y{n, h, w, o}, wk{k, k, c, o};
  const std::array<Dims, 3> want = op == 0 ? std::array{x, wk, y} : op == 1 ? std::array{y, wk, x}
                                                                            : std::array{x, y, wk};
  const std::array<decltype(da), 3> got{da, b.dimensions(), dout};
  for (int i = 0; i < 3; ++i)
    if (!std::equal(want[i].begin(), want[i].end(), got[i].begin(), got[i].end()))
      return ffi::Error::InvalidArgument("operand shapes do not match op " + std::to_string(op));
  try {
    Plan& plan = plan_for(op, n, h, w, c, o, k, any_layout != 0);
    auto& eng = cpu_engine();
    thread_local dnnl::stream stream(eng);
    void* ptr[3] = {a.untyped_data(), b.untyped_data(), out->untyped_data()};
    std::unordered_map<int, memory> args;
    std::optional<memory> result_user;
    for (int i = 0; i < 3; ++i) {
      memory user(plan.user[i], eng, ptr[i]);
      if (!plan.reorder[i]) {
        args[plan.arg[i]] = user;
        continue;
      }
      memory lib(plan.lib[i], eng);  // scratch in the primitive's layout, allocated by oneDNN
      if (i < 2) plan.reorder[i]->execute(stream, user, lib);
      else result_user = user;
      args[plan.arg[i]] = lib;
    }
    plan.conv.execute(stream, args);
    if (result_user) plan.reorder[2]->execute(stream, args[plan.arg[2]], *result_user);
    stream.wait();
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("oneDNN: ") + e.what());
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(TdcConv2dOnednn, conv_impl,
                              ffi::Ffi::Bind()
                                  .Arg<Bf16>()
                                  .Arg<Bf16>()
                                  .Ret<Bf16>()
                                  .Attr<int64_t>("op")
                                  .Attr<int64_t>("any_layout"));

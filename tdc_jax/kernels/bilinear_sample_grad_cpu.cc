// The gradient of bilinear sampling as an XLA FFI handler for the CPU.
//
// XLA's CPU backend differentiates a gather into one scatter-add per bilinear tap, each fed by a
// materialised weighted copy of the cotangent, plus separate gathers for the coordinate gradient: many
// memory-bound passes over the (samples, channels) cotangent. This handler makes one pass: for every sample
// it adds the four weighted taps into the image gradient and, from the same taps, computes the coordinate
// gradient (like PyTorch's grid_sampler_2d_backward). Its semantics equal the gradient of
// tdc_jax.geometry.bilinear_sample: pixel centres at integer coordinates, taps outside the image contribute
// zero, coordinates clipped to [-2, size + 1] first.
//
// Operands (any number of leading batch dimensions B..., the same for every operand; float32 or float64):
//   image (B..., Hs, Ws, C), uv (B..., N, 2) with u = column and v = row, cotangent (B..., N, C)
//   -> image gradient (B..., Hs, Ws, C), uv gradient (B..., N, 2).
// Samples are split into chunks run on XLA's intra-op thread pool; each chunk adds into its own copy of the
// image gradient (no atomics) and the copies are summed at the end.
//
// Built at first use by tdc_jax/kernels/__init__.py against the installed jaxlib's FFI headers.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "parallel_chunks.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

struct Geometry {
  int64_t batch, hs, ws, channels, samples;
};

// The four taps of one sample: flat pixel indices (-1 where the tap is outside the image) and weights.
template <typename T>
struct Taps {
  int64_t index[4];
  T weight[4];
  T fu, fv;
};

// Clamps to [lo, hi]; NaN becomes lo (so the integer cast below is always defined).
template <typename T>
inline T clamp_or_low(T x, T lo, T hi) {
  return x > lo ? (x < hi ? x : hi) : lo;
}

template <typename T>
inline Taps<T> taps_at(T u, T v, int64_t hs, int64_t ws) {
  u = clamp_or_low(u, T(-2), T(ws + 1));
  v = clamp_or_low(v, T(-2), T(hs + 1));
  const T u0f = std::floor(u), v0f = std::floor(v);
  const int64_t u0 = static_cast<int64_t>(u0f), v0 = static_cast<int64_t>(v0f);
  Taps<T> t;
  t.fu = u - u0f;
  t.fv = v - v0f;
  const T wu[2] = {T(1) - t.fu, t.fu}, wv[2] = {T(1) - t.fv, t.fv};
  for (int k = 0; k < 4; ++k) {
    const int64_t uu = u0 + (k & 1), vv = v0 + (k >> 1);
    const bool inside = uu >= 0 && uu < ws && vv >= 0 && vv < hs;
    t.index[k] = inside ? vv * ws + uu : -1;
    t.weight[k] = inside ? wu[k & 1] * wv[k >> 1] : T(0);
  }
  return t;
}

ffi::Error check_shapes(const ffi::AnyBuffer& image, const ffi::AnyBuffer& uv, const ffi::AnyBuffer& ct,
                        Geometry* g) {
  const auto id = image.dimensions(), ud = uv.dimensions(), cd = ct.dimensions();
  const size_t rank = id.size();
  if (rank < 3 || ud.size() != rank - 1 || cd.size() != rank - 1 || ud.back() != 2 || cd.back() != id.back() ||
      cd[rank - 3] != ud[rank - 3]) {
    return ffi::Error::InvalidArgument(
        "bilinear_sample_grad: operands must be image (B..., Hs, Ws, C), uv (B..., N, 2), cotangent (B..., N, C)");
  }
  g->batch = 1;
  for (size_t i = 0; i + 3 < rank; ++i) {
    if (id[i] != ud[i] || id[i] != cd[i]) {
      return ffi::Error::InvalidArgument("bilinear_sample_grad: the operands' batch dimensions differ");
    }
    g->batch *= id[i];
  }
  g->hs = id[rank - 3];
  g->ws = id[rank - 2];
  g->channels = id[rank - 1];
  g->samples = ud[rank - 3];
  return ffi::Error::Success();
}

// Adds the image gradient of samples [begin, end) (flat over batch and samples) into `grad_image`, which
// covers every batch element, and writes their uv gradient. Taps outside the image read `zeros` and add
// into a discarded row of their own (`discard` holds 4 rows of C), so the channel loop has no branches and
// vectorises.
template <typename T>
void sample_backward(const Geometry& g, const T* image, const T* uv, const T* ct, const T* zeros, T* discard,
                     T* grad_image, T* grad_uv, int64_t begin, int64_t end) {
  const int64_t C = g.channels, pixels = g.hs * g.ws;
  for (int64_t s = begin; s < end; ++s) {
    const int64_t offset = (s / g.samples) * pixels * C;
    const Taps<T> t = taps_at(uv[2 * s], uv[2 * s + 1], g.hs, g.ws);
    const T* p[4];
    T* q[4];
    for (int k = 0; k < 4; ++k) {
      p[k] = t.index[k] < 0 ? zeros : image + offset + t.index[k] * C;
      q[k] = t.index[k] < 0 ? discard + k * C : grad_image + offset + t.index[k] * C;
    }
    const T* __restrict p0 = p[0];
    const T* __restrict p1 = p[1];
    const T* __restrict p2 = p[2];
    const T* __restrict p3 = p[3];
    T* __restrict q0 = q[0];
    T* __restrict q1 = q[1];
    T* __restrict q2 = q[2];
    T* __restrict q3 = q[3];
    const T* __restrict gs = ct + s * C;
    const T w0 = t.weight[0], w1 = t.weight[1], w2 = t.weight[2], w3 = t.weight[3];
    const T fu = t.fu, fv = t.fv;
    // d value / du = (1 - fv) (p1 - p0) + fv (p3 - p2); d value / dv = (1 - fu) (p2 - p0) + fu (p3 - p1).
    T du = 0, dv = 0;
#pragma omp simd reduction(+ : du, dv)
    for (int64_t c = 0; c < C; ++c) {
      const T gc = gs[c];
      q0[c] += w0 * gc;
      q1[c] += w1 * gc;
      q2[c] += w2 * gc;
      q3[c] += w3 * gc;
      du += gc * ((T(1) - fv) * (p1[c] - p0[c]) + fv * (p3[c] - p2[c]));
      dv += gc * ((T(1) - fu) * (p2[c] - p0[c]) + fu * (p3[c] - p1[c]));
    }
    // The clip in taps_at has zero gradient outside [-2, size + 1], where every tap is outside anyway. A NaN
    // coordinate (whose sampled value is NaN) adds nothing to the image gradient and gets a NaN gradient.
    if (std::isnan(uv[2 * s]) || std::isnan(uv[2 * s + 1])) du = dv = std::numeric_limits<T>::quiet_NaN();
    grad_uv[2 * s] = du;
    grad_uv[2 * s + 1] = dv;
  }
}

template <typename T>
ffi::Error backward_typed(ffi::ThreadPool pool, const Geometry& g, const T* image, const T* uv, const T* ct,
                          T* grad_image, T* grad_uv) {
  constexpr int64_t kMinSamplesPerChunk = 8192;
  const int64_t total = g.batch * g.samples;
  const int64_t image_size = g.batch * g.hs * g.ws * g.channels;
  const int64_t threads = std::clamp<int64_t>(pool.num_threads(), 1, 16);
  const int64_t chunks = std::clamp<int64_t>(total / kMinSamplesPerChunk, 1, threads);
  // With at least one batch element per chunk, chunks own disjoint parts of the image gradient. Otherwise
  // chunk 0 adds straight into the output and the others into scratch copies summed afterwards.
  const bool by_batch = g.batch >= chunks;
  std::vector<T> scratch(static_cast<size_t>(by_batch ? 0 : (chunks - 1) * image_size), T(0));
  const std::vector<T> zeros(static_cast<size_t>(g.channels), T(0));
  std::vector<T> discard(static_cast<size_t>(chunks * 4 * g.channels));
  std::fill(grad_image, grad_image + image_size, T(0));
  tdc::parallel_chunks(pool, chunks, [&](int64_t c) {
    const int64_t begin = by_batch ? g.batch * c / chunks * g.samples : total * c / chunks;
    const int64_t end = by_batch ? g.batch * (c + 1) / chunks * g.samples : total * (c + 1) / chunks;
    T* target = by_batch || c == 0 ? grad_image : scratch.data() + (c - 1) * image_size;
    sample_backward(g, image, uv, ct, zeros.data(), discard.data() + c * 4 * g.channels, target, grad_uv,
                    begin, end);
  });
  for (int64_t c = 1; c < chunks && !by_batch; ++c) {
    const T* part = scratch.data() + (c - 1) * image_size;
    for (int64_t i = 0; i < image_size; ++i) grad_image[i] += part[i];
  }
  return ffi::Error::Success();
}

ffi::Error backward_impl(ffi::ThreadPool pool, ffi::AnyBuffer image, ffi::AnyBuffer uv, ffi::AnyBuffer ct,
                         ffi::Result<ffi::AnyBuffer> grad_image, ffi::Result<ffi::AnyBuffer> grad_uv) {
  Geometry g;
  if (ffi::Error e = check_shapes(image, uv, ct, &g); e.failure()) return e;
  const auto dtype = image.element_type();
  if (uv.element_type() != dtype || ct.element_type() != dtype || grad_image->element_type() != dtype ||
      grad_uv->element_type() != dtype) {
    return ffi::Error::InvalidArgument("bilinear_sample_grad: every operand must share one dtype");
  }
  switch (dtype) {
    case ffi::F32:
      return backward_typed(pool, g, image.typed_data<float>(), uv.typed_data<float>(), ct.typed_data<float>(),
                            grad_image->typed_data<float>(), grad_uv->typed_data<float>());
    case ffi::F64:
      return backward_typed(pool, g, image.typed_data<double>(), uv.typed_data<double>(),
                            ct.typed_data<double>(), grad_image->typed_data<double>(),
                            grad_uv->typed_data<double>());
    default:
      return ffi::Error::InvalidArgument("bilinear_sample_grad: dtype must be float32 or float64");
  }
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(TdcBilinearSampleGrad, backward_impl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Arg<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>());

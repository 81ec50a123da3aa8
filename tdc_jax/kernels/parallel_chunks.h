// parallel_chunks: runs body(chunk) for chunk in [0, chunks) on the calling thread and XLA's intra-op pool.
// Shared by the CPU kernels of this directory.
#pragma once

#include <atomic>
#include <cstdint>
#include <memory>
#include <thread>

#include "xla/ffi/api/ffi.h"

namespace tdc {

// The caller takes chunks too and waits only for chunks another thread has started, so a busy pool (even
// one whose threads are all inside this handler) cannot deadlock it.
template <typename Body>
void parallel_chunks(xla::ffi::ThreadPool& pool, int64_t chunks, const Body& body) {
  struct State {
    std::atomic<int64_t> next{0}, done{0};
  };
  auto state = std::make_shared<State>();
  auto work = [state, chunks, &body] {
    for (int64_t c; (c = state->next.fetch_add(1)) < chunks;) {
      body(c);
      state->done.fetch_add(1, std::memory_order_release);
    }
  };
  // A helper that starts after the caller finished finds no chunk left and touches only `state`.
  for (int64_t i = 1; i < chunks; ++i) pool.Schedule([work] { work(); });
  work();
  while (state->done.load(std::memory_order_acquire) < chunks) std::this_thread::yield();
}

}  // namespace tdc

// A fixed set of worker threads, made once by whoever owns the pool (the predictor); work is split
// into index ranges that the caller's thread shares with the workers. Nothing is allocated or spawned
// per call. Ops find the pool of the running prediction through ThreadPool::current().
#pragma once

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdint>
#include <mutex>
#include <thread>
#include <type_traits>
#include <vector>

#include "r2diff/tensor.hpp"

namespace r2diff {

class ThreadPool {
 public:
  // threads = the total that works on a call, the caller's thread included (1: no workers).
  explicit ThreadPool(int threads) {
    for (int i = 1; i < std::max(threads, 1); ++i) workers_.emplace_back([this, i] { work(i); });
  }
  ThreadPool(const ThreadPool&) = delete;
  ThreadPool& operator=(const ThreadPool&) = delete;
  ~ThreadPool() {
    {
      std::lock_guard<std::mutex> lock(mutex_);
      stopping_.store(true, std::memory_order_release);
    }
    wake_.notify_all();
    for (auto& worker : workers_) worker.join();
  }

  int size() const { return static_cast<int>(workers_.size()) + 1; }

  // Calls fn(begin, end) on contiguous slices covering [0, count), one slice per thread.
  template <typename Fn>
  void parallel_for(Index count, Fn&& fn) {
    const int parts = static_cast<int>(std::min<Index>(size(), count));
    if (parts <= 1) {
      if (count > 0) fn(Index{0}, count);
      return;
    }
    using Callable = std::remove_reference_t<Fn>;
    auto trampoline = [](void* context, Index begin, Index end) { (*static_cast<Callable*>(context))(begin, end); };
    task_ = trampoline;
    context_ = const_cast<void*>(static_cast<const void*>(&fn));
    count_ = count;
    parts_ = parts;
    pending_.store(size() - 1, std::memory_order_relaxed);  // every worker acknowledges, idle ones too
    {
      // Published under the lock so that a worker deciding to sleep cannot miss it; the lock is
      // uncontended unless a worker is on its way to sleep, and the notify is skipped when none sleeps.
      std::lock_guard<std::mutex> lock(mutex_);
      generation_.store(generation_.load(std::memory_order_relaxed) + 1, std::memory_order_release);
      if (sleeping_ > 0) wake_.notify_all();
    }
    run_part(0, trampoline, context_, count, parts);
    if (!spin_until([this] { return pending_.load(std::memory_order_acquire) == 0; })) {
      std::unique_lock<std::mutex> lock(mutex_);
      caller_sleeping_ = true;
      done_.wait(lock, [this] { return pending_.load(std::memory_order_acquire) == 0; });
      caller_sleeping_ = false;
    }
  }

  // The pool of the prediction running on this thread, or null (then ops run serially).
  static ThreadPool*& current() {
    static thread_local ThreadPool* pool = nullptr;
    return pool;
  }

  // Makes a pool current for the scope of one call.
  class Scope {
   public:
    explicit Scope(ThreadPool* pool) : previous_(current()) { current() = pool; }
    ~Scope() { current() = previous_; }
    Scope(const Scope&) = delete;
    Scope& operator=(const Scope&) = delete;

   private:
    ThreadPool* previous_;
  };

 private:
  using Task = void (*)(void*, Index, Index);

  // A step has dozens of parallel regions a few microseconds apart, and waking a sleeping thread costs
  // tens of microseconds on a virtual machine, so both sides poll this long before they sleep.
  static constexpr std::chrono::microseconds kSpinTime{200};

  template <typename Ready>
  static bool spin_until(Ready ready) {
    const auto deadline = std::chrono::steady_clock::now() + kSpinTime;
    for (;;) {
      for (int i = 0; i < 64; ++i) {
        if (ready()) return true;
        pause();
      }
      if (std::chrono::steady_clock::now() >= deadline) return ready();
      // On a busy machine the thread being waited for may be queued behind this one: let it run.
      std::this_thread::yield();
    }
  }

  static void pause() {
#if defined(__x86_64__) || defined(__i386__)
    __builtin_ia32_pause();
#elif defined(__aarch64__)
    asm volatile("yield");
#endif
  }

  static void run_part(int part, Task task, void* context, Index count, int parts) {
    const Index begin = count * part / parts, end = count * (part + 1) / parts;
    if (begin < end) task(context, begin, end);
  }

  void work(int part) {
    std::uint64_t seen = 0;
    for (;;) {
      const auto published = [&] {
        return generation_.load(std::memory_order_acquire) != seen || stopping_.load(std::memory_order_acquire);
      };
      if (!spin_until(published)) {
        std::unique_lock<std::mutex> lock(mutex_);
        ++sleeping_;
        wake_.wait(lock, published);
        --sleeping_;
      }
      if (stopping_.load(std::memory_order_acquire)) return;
      seen = generation_.load(std::memory_order_acquire);
      // The fields were written before the generation was released and stay until every worker is done.
      if (part < parts_) run_part(part, task_, context_, count_, parts_);
      if (pending_.fetch_sub(1, std::memory_order_acq_rel) == 1) {
        std::lock_guard<std::mutex> lock(mutex_);
        if (caller_sleeping_) done_.notify_one();
      }
    }
  }

  std::vector<std::thread> workers_;
  std::mutex mutex_;
  std::condition_variable wake_, done_;
  // Written by the caller between regions, read by workers after they acquire the new generation.
  Task task_ = nullptr;
  void* context_ = nullptr;
  Index count_ = 0;
  int parts_ = 0;
  std::atomic<int> pending_{0};
  std::atomic<std::uint64_t> generation_{0};
  std::atomic<bool> stopping_{false};
  int sleeping_ = 0;             // workers waiting on wake_ (guarded by mutex_)
  bool caller_sleeping_ = false;  // the caller waits on done_ (guarded by mutex_)
};

// Runs fn over [0, count) on the current pool when the work is worth splitting, else inline.
template <typename Fn>
void parallel_for(Index count, Index work_per_item, Fn&& fn) {
  ThreadPool* pool = ThreadPool::current();
  constexpr Index kMinWork = 1 << 15;  // below this, waking a worker costs more than it saves
  if (pool == nullptr || pool->size() == 1 || count < 2 || count * work_per_item < kMinWork)
    fn(Index{0}, count);
  else
    pool->parallel_for(count, fn);
}

}  // namespace r2diff

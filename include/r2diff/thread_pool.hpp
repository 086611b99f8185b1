// A fixed set of worker threads, made once by whoever owns the pool (the predictor); work is split
// into index ranges that the caller's thread shares with the workers. Nothing is allocated or spawned
// per call. Ops find the pool of the running prediction through ThreadPool::current().
#pragma once

#include <algorithm>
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
      stopping_ = true;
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
    {
      std::lock_guard<std::mutex> lock(mutex_);
      task_ = trampoline;
      context_ = const_cast<void*>(static_cast<const void*>(&fn));
      count_ = count;
      parts_ = parts;
      pending_ = parts - 1;
      ++generation_;
    }
    wake_.notify_all();
    run_part(0, trampoline, context_, count, parts);
    std::unique_lock<std::mutex> lock(mutex_);
    done_.wait(lock, [this] { return pending_ == 0; });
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

  static void run_part(int part, Task task, void* context, Index count, int parts) {
    const Index begin = count * part / parts, end = count * (part + 1) / parts;
    if (begin < end) task(context, begin, end);
  }

  void work(int part) {
    std::uint64_t seen = 0;
    for (;;) {
      Task task;
      void* context;
      Index count;
      int parts;
      {
        std::unique_lock<std::mutex> lock(mutex_);
        wake_.wait(lock, [&] { return stopping_ || generation_ != seen; });
        if (stopping_) return;
        seen = generation_;
        task = task_, context = context_, count = count_, parts = parts_;
      }
      if (part < parts) run_part(part, task, context, count, parts);
      {
        std::lock_guard<std::mutex> lock(mutex_);
        if (part < parts && --pending_ == 0) done_.notify_one();
      }
    }
  }

  std::vector<std::thread> workers_;
  std::mutex mutex_;
  std::condition_variable wake_, done_;
  Task task_ = nullptr;
  void* context_ = nullptr;
  Index count_ = 0;
  int parts_ = 0;
  int pending_ = 0;
  std::uint64_t generation_ = 0;
  bool stopping_ = false;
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

#include "oaaformer/parallel.h"

#include <atomic>

#ifdef OAAFORMER_HAVE_OPENMP
#include <omp.h>
#include <pthread.h>
#endif

namespace oaaformer {

namespace {
// GNU libgomp is not fork-safe: once a process has run a parallel region, a forked child that
// starts another one waits forever for pool threads that were not copied (e.g. a DataLoader
// worker after the parent built a batch). Children of such a process therefore run serially.
std::atomic<bool> g_parallel_used{false};
std::atomic<bool> g_serial_child{false};

#ifdef OAAFORMER_HAVE_OPENMP
void on_fork_child() {
  if (g_parallel_used.load()) g_serial_child.store(true);
}
const int g_atfork_registered = pthread_atfork(nullptr, nullptr, &on_fork_child);
#endif
}  // namespace

int hardware_threads() {
#ifdef OAAFORMER_HAVE_OPENMP
  return omp_get_num_procs();
#else
  return 1;
#endif
}

int resolve_threads(int requested) {
  if (g_serial_child.load()) return 1;
  // More threads than the hardware has never help and, in the tens of thousands, exhaust the
  // process (each OpenMP thread reserves a stack): cap at the hardware count.
  const int hardware = hardware_threads() < 1 ? 1 : hardware_threads();
  const int threads = requested <= 0 || requested > hardware ? hardware : requested;
  if (threads > 1) g_parallel_used.store(true);
  return threads;
}

bool have_openmp() {
#ifdef OAAFORMER_HAVE_OPENMP
  return true;
#else
  return false;
#endif
}

bool serial_after_fork() { return g_serial_child.load(); }

}  // namespace oaaformer

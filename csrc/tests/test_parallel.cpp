#include "oaaformer/parallel.h"
#include "test_util.h"

#include <sys/wait.h>
#include <unistd.h>

#include <atomic>

// A forked child of a process that ran a parallel region must get one thread (libgomp would
// deadlock on the parent's pool) and still compute; the child reports through its exit code.
static void check_fork_child_runs_serially() {
  std::atomic<int> sum{0};
  const int threads = oaaformer::resolve_threads(2);
#pragma omp parallel for num_threads(threads) if (threads > 1)
  for (int i = 0; i < 64; ++i) sum += i;
  OAA_CHECK(sum.load() == 2016);
  OAA_CHECK(!oaaformer::serial_after_fork());

  const pid_t pid = fork();
  if (pid == 0) {
    alarm(60);  // a regression hangs: SIGALRM turns it into a failure instead
    const int t = oaaformer::resolve_threads(4);
    std::atomic<int> s{0};
#pragma omp parallel for num_threads(t) if (t > 1)
    for (int i = 0; i < 64; ++i) s += i;
    const bool expect_serial = oaaformer::have_openmp();
    const bool ok = s.load() == 2016 && (t == 1) == expect_serial &&
                    oaaformer::serial_after_fork() == expect_serial;
    _exit(ok ? 0 : 1);
  }
  OAA_CHECK(pid > 0);
  int status = 0;
  OAA_CHECK(waitpid(pid, &status, 0) == pid);
  OAA_CHECK(WIFEXITED(status) && WEXITSTATUS(status) == 0);
  OAA_CHECK(oaaformer::resolve_threads(2) == 2);  // the parent keeps its threads
}

int main() {
  const int hw = oaaformer::hardware_threads();
  OAA_CHECK(hw >= 1);
  OAA_CHECK(oaaformer::resolve_threads(0) == hw);
  OAA_CHECK(oaaformer::resolve_threads(1) == 1);
  OAA_CHECK(oaaformer::resolve_threads(hw) == hw);
  // far more than any machine has: capped at the hardware count (once a crash in OpenMP)
  OAA_CHECK(oaaformer::resolve_threads(100000) == hw);
  OAA_CHECK(oaaformer::resolve_threads(hw + 1) == hw);
  if (hw >= 2) check_fork_child_runs_serially();  // needs a parallel region in the parent
  return oaaformer_test::finish("test_parallel");
}

// Thread-count plumbing shared by every kernel. Kernels take the thread count as an explicit
// argument (no global state); work is split so results never depend on it.
#pragma once
#include <cstdint>

namespace oaaformer {

// Number of hardware threads OpenMP would use by default (1 without OpenMP).
int hardware_threads();

// Clamp a requested thread count: <= 0 means "all hardware threads", and a count above the
// hardware's is capped at it (the Python layer warns about that). Returns 1 in a process
// forked after this one ran a parallel region (libgomp would deadlock there); every kernel gets
// its thread count here and opens an OpenMP region only when the count is > 1.
int resolve_threads(int requested);

// True in a forked child that runs serially for the reason above.
bool serial_after_fork();

// True when the library was compiled with OpenMP.
bool have_openmp();

}  // namespace oaaformer

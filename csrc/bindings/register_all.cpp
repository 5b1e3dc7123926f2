#include "bindings.h"

namespace oaaformer::bindings {

// One line per bind_<op>.cpp.
void register_all(pybind11::module_& m) {
  bind_ops(m);
  bind_registration(m);
  bind_kpconv(m);
}

}  // namespace oaaformer::bindings

#include <pybind11/pybind11.h>
#include "mvpnp.h"
PYBIND11_MODULE(_mvpnp, m) { m.def("version", &mvpnp::version); }

// Results returned straight into Python NamedTuple classes registered by name.
#pragma once

#include <pybind11/pybind11.h>

#include <stdexcept>
#include <string>
#include <vector>

namespace mvpnp_py {

namespace py = pybind11;

// The result classes are Python NamedTuples (mvpvnet.pnp.PnPResult, PnPBatchResult), registered
// once by set_result_classes. Their fields are matched to ours by name there, so a result is built
// straight into the class, without a Python-level conversion per solve.
inline const char* const kResultFields[] = {"R", "t", "cost", "rms_px", "iterations", "converged", "views_used",
                                     "view_scores", "init", "cov"};
inline const char* const kBatchFields[] = {"R", "t", "cost", "rms_px", "iterations", "converged", "views_used",
                                    "view_scores", "error", "cov"};
constexpr size_t kNumFields = 10;

struct ResultClass {
  py::object cls;               // a tuple subclass with _fields
  std::vector<size_t> slot;     // slot[k]: our field at the class's position k
};
inline ResultClass g_result, g_batch;  // set once at import, under the GIL

inline ResultClass Register(py::handle cls, const char* const (&ours)[kNumFields], const char* what) {
  if (!PyType_Check(cls.ptr()) || !PyType_IsSubtype(reinterpret_cast<PyTypeObject*>(cls.ptr()), &PyTuple_Type))
    throw py::type_error(std::string(what) + ": expected a NamedTuple class");
  ResultClass rc{py::reinterpret_borrow<py::object>(cls), {}};
  for (py::handle f : py::tuple(cls.attr("_fields"))) {
    const std::string name = py::str(f);
    size_t k = 0;
    while (k < kNumFields && name != ours[k]) ++k;
    if (k == kNumFields) throw py::type_error(std::string(what) + ": unknown field '" + name + "'");
    rc.slot.push_back(k);
  }
  if (rc.slot.size() != kNumFields) throw py::type_error(std::string(what) + ": expected " +
                                                         std::to_string(kNumFields) + " fields");
  return rc;
}

inline py::object Build(const ResultClass& rc, py::object (&values)[kNumFields]) {
  if (!rc.cls) throw std::runtime_error("mvpvnet._mvpnp: set_result_classes was not called");
  py::tuple t(kNumFields);
  for (size_t k = 0; k < kNumFields; ++k) t[k] = values[rc.slot[k]];
  // tuple.__new__(cls, t), as NamedTuple._make does
  py::tuple args = py::make_tuple(t);
  PyObject* o = PyTuple_Type.tp_new(reinterpret_cast<PyTypeObject*>(rc.cls.ptr()), args.ptr(), nullptr);
  if (o == nullptr) throw py::error_already_set();
  return py::reinterpret_steal<py::object>(o);
}

}  // namespace mvpnp_py

// Checked conversion of Python objects to C-contiguous numpy arrays for the binding: a wrong shape
// or type raises InputError (ValueError in Python) naming the argument.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <initializer_list>
#include <string>

#include "pnp/mvpnp.h"

namespace mvpnp_py {

namespace py = pybind11;

using DArr = py::array_t<double, py::array::c_style | py::array::forcecast>;
using BArr = py::array_t<bool, py::array::c_style | py::array::forcecast>;

[[noreturn]] inline void Fail(const std::string& name, const std::string& what) {
  throw mvpnp::InputError(name + ": " + what);
}

inline std::string ShapeStr(const py::array& a) {
  std::string s = "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) s += (i ? ", " : "") + std::to_string(a.shape(i));
  return s + (a.ndim() == 1 ? ",)" : ")");
}

inline std::string WantStr(std::initializer_list<py::ssize_t> shape, const char* dims) {
  std::string s = "(";
  size_t i = 0;
  for (const py::ssize_t d : shape) {
    s += i ? ", " : "";
    s += d >= 0 ? std::to_string(d) : std::string(1, dims[i]);
    ++i;
  }
  return s + (shape.size() == 1 ? ",)" : ")");
}

// Converts h to a C-contiguous array of T with the given shape (-1: any size); raises naming `name`.
// An array that already is C-contiguous float64 (bool) is used in place, without a copy.
template <typename Arr>
Arr AsArray(py::handle h, const std::string& name, std::initializer_list<py::ssize_t> shape, const char* dims) {
  if (h.is_none()) Fail(name, "missing (got None)");
  Arr a = Arr::ensure(h);
  if (!a) {
    PyErr_Clear();
    Fail(name, "cannot be read as a numeric array");
  }
  bool ok = a.ndim() == static_cast<py::ssize_t>(shape.size());
  py::ssize_t i = 0;
  for (const py::ssize_t d : shape) {
    if (!ok) break;
    ok = d < 0 || a.shape(i) == d;
    ++i;
  }
  if (!ok) Fail(name, "expected shape " + WantStr(shape, dims) + ", got " + ShapeStr(a));
  return a;
}

}  // namespace mvpnp_py

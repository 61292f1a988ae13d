// Checked conversion of Python objects to C-contiguous numpy arrays and to numbers for the binding: a
// wrong shape, a kind of number that a cast would change silently (complex, bool, strings, objects), or a
// scalar of the wrong type raises InputError (ValueError in Python) naming the argument.
#pragma once

#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <initializer_list>
#include <string>
#include <type_traits>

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

// A numpy array kind in words ("a complex array").
inline std::string KindName(char kind) {
  switch (kind) {
    case 'b': return "a bool array";
    case 'i': case 'u': return "an integer array";
    case 'f': return "a float array";
    case 'c': return "a complex array";
    case 'O': return "an object array";
    case 'U': return "a string array";
    case 'S': return "a bytes array";
    default: return "an array of kind '" + std::string(1, kind) + "'";
  }
}

// h as a numpy array of its own dtype (no conversion yet), with the given shape (-1: any size).
inline py::array RawArray(py::handle h, const std::string& name, std::initializer_list<py::ssize_t> shape,
                          const char* dims) {
  if (h.is_none()) Fail(name, "missing (got None)");
  py::array a = py::array::ensure(h);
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

// Converts h to a C-contiguous array of Arr's numbers with the given shape (-1: any size); raises naming
// `name`. Floating-point arrays take real numbers, integer arrays integers: what a cast would change (a
// complex's imaginary part, True = 1, a string parsed, a float truncated) is refused. An array that
// already has Arr's dtype and is C-contiguous is used in place, without a copy.
template <typename Arr>
Arr AsArray(py::handle h, const std::string& name, std::initializer_list<py::ssize_t> shape, const char* dims) {
  using T = typename Arr::value_type;
  static_assert(!std::is_same_v<T, bool>, "masks go through AsMask");
  const py::array raw = RawArray(h, name, shape, dims);
  const char kind = raw.dtype().kind();
  const bool real = std::is_floating_point_v<T>;
  if (!std::strchr(real ? "iuf" : "iu", kind))
    Fail(name, std::string("expected ") + (real ? "real numbers" : "integers") + ", got " + KindName(kind));
  return Arr::ensure(raw);
}

// A keypoint or pixel mask: bools, or numbers that are all 0 or 1 (NaN, 0.5, 2 are refused, not cast to
// true); Arr holds one byte per entry (bool or uint8), nonzero = set.
template <typename Arr>
Arr AsMask(py::handle h, const std::string& name, std::initializer_list<py::ssize_t> shape, const char* dims) {
  static_assert(sizeof(typename Arr::value_type) == 1, "a mask is one byte per entry");
  const py::array raw = RawArray(h, name, shape, dims);
  const char kind = raw.dtype().kind();
  if (kind == 'b') return Arr::ensure(raw);
  if (!std::strchr("iuf", kind)) Fail(name, "expected a mask of bools (or of numbers 0 and 1), got " + KindName(kind));
  const auto refuse = [&](double x) {
    char buf[32];
    std::snprintf(buf, sizeof buf, "%.6g", x);
    Fail(name, std::string("expected a mask of bools (or of numbers 0 and 1), got ") + buf);
  };
  if (kind == 'u' && raw.itemsize() == 1) {  // bytes, the common non-bool mask: checked without a copy to float
    const auto b = py::array_t<std::uint8_t, py::array::c_style>::ensure(raw);
    const std::uint8_t* p = b.data();
    for (py::ssize_t i = 0; i < b.size(); ++i)
      if (p[i] > 1) refuse(p[i]);
  } else {
    const DArr d = DArr::ensure(raw);
    const double* p = d.data();
    for (py::ssize_t i = 0; i < d.size(); ++i)
      if (!(p[i] == 0.0 || p[i] == 1.0)) refuse(p[i]);
  }
  return Arr::ensure(raw);
}

// A real number from a Python int or float, a numpy integer or float, or a 0-d array of them; refused
// naming `name`: bool, complex, str / bytes and anything else (pybind11 would take True as 1.0).
inline double Real(py::handle h, const std::string& name) {
  PyObject* o = h.ptr();
  if (PyFloat_Check(o)) return PyFloat_AS_DOUBLE(o);
  if (PyLong_Check(o) && !PyBool_Check(o)) {
    const double x = PyLong_AsDouble(o);
    if (x == -1.0 && PyErr_Occurred()) {
      PyErr_Clear();
      Fail(name, "too large for a float");
    }
    return x;
  }
  py::array a = py::array::ensure(h);
  if (!a) PyErr_Clear();
  if (PyBool_Check(o) || !a || a.ndim() != 0 || !std::strchr("iuf", a.dtype().kind()))
    Fail(name, "expected a real number, got " + std::string(py::repr(h)));
  return *DArr::ensure(a).data();
}

// An integer in [lo, hi] from a Python int, a numpy integer or a 0-d integer array; refused naming `name`:
// bool, floats (even integral ones), anything else, and values outside the range.
inline long long Integer(py::handle h, const std::string& name, long long lo, long long hi) {
  PyObject* o = h.ptr();
  const std::string range = " (expected " + std::to_string(lo) + ".." + std::to_string(hi) + ")";
  long long v;
  if (PyLong_Check(o) && !PyBool_Check(o)) {
    int overflow = 0;
    v = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow) Fail(name, std::string(py::repr(h)) + " is out of range" + range);
  } else {
    py::array a = py::array::ensure(h);
    if (!a) PyErr_Clear();
    if (PyBool_Check(o) || !a || a.ndim() != 0 || !std::strchr("iu", a.dtype().kind()))
      Fail(name, "expected an integer, got " + std::string(py::repr(h)));
    if (a.dtype().kind() == 'u' && a.itemsize() == 8) {
      const auto u = *py::array_t<std::uint64_t, py::array::forcecast>::ensure(a).data();
      if (u > static_cast<std::uint64_t>(hi)) Fail(name, std::to_string(u) + " is out of range" + range);
      v = static_cast<long long>(u);
    } else {
      v = *py::array_t<long long, py::array::forcecast>::ensure(a).data();
    }
  }
  if (v < lo || v > hi) Fail(name, std::to_string(v) + " is out of range" + range);
  return v;
}

}  // namespace mvpnp_py

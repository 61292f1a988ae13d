// pybind11 face of the multi-view PnP library. Every solve takes its arrays by position or name and
// its settings as one keyword-only PnPOptions: mvpnp::Options, built from option names (the tables in
// pnp/mvpnp.h, exported as WEIGHTINGS / INITS / LOSSES). Results come back as the named classes
// Result and BatchResult. Every array is checked (shape, kind of number: a cast never changes a value
// silently) and every scalar is a real number or an integer before the solver runs, and
// mvpnp::InputError becomes ValueError.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <Eigen/Core>
#include <climits>
#include <initializer_list>
#include <string>
#include <vector>

#include "pnp/mvpnp.h"
#include "python/py_arrays.h"
#include "python/py_results.h"

namespace py = pybind11;
using namespace pybind11::literals;

namespace {

using mvpnp_py::AsArray;
using mvpnp_py::AsMask;
using mvpnp_py::BArr;
using mvpnp_py::DArr;
using mvpnp_py::Fail;
using mvpnp_py::Integer;
using mvpnp_py::Real;

template <class E, size_t N>
py::tuple Names(const mvpnp::EnumName<E> (&table)[N]) {
  py::tuple t(N);
  for (size_t i = 0; i < N; ++i) t[i] = py::str(table[i].name);
  return t;
}

// A str goes to the library's parser; anything else is refused here with the same choices.
template <class E, size_t N>
E ParseOption(py::handle h, const mvpnp::EnumName<E> (&table)[N], E (*parse)(const std::string&), const char* arg) {
  if (py::isinstance<py::str>(h)) return parse(h.cast<std::string>());
  const std::string choices = py::repr(Names(table)), got = py::repr(h);
  Fail(arg, "expected one of " + choices + ", got " + got);
}

// The option name of a value, from the same table.
template <class E, size_t N>
const char* NameOf(const mvpnp::EnumName<E> (&table)[N], E value) {
  for (const auto& e : table)
    if (e.value == value) return e.name;
  throw std::logic_error("mvpnp: an option value without a name");
}

// PnPOptions(*, weighting, init, reject_ratio, loss, loss_scale_px, initial_pose, max_iterations): the
// names and the pose's form are checked here, the value ranges by mvpnp::Solve before it starts. Each
// solve sets o.naming, the spelling of its own arguments in error messages.
mvpnp::Options MakeOptions(py::handle weighting, py::handle init, py::handle reject_ratio, py::handle loss,
                           py::handle loss_scale_px, py::handle initial_pose, py::handle max_iterations) {
  mvpnp::Options o;
  o.weighting = ParseOption(weighting, mvpnp::kWeightingNames, &mvpnp::ParseWeighting, "weighting");
  o.init = init.is_none() ? mvpnp::Init::kAuto : ParseOption(init, mvpnp::kInitNames, &mvpnp::ParseInit, "init");
  o.reject_ratio = Real(reject_ratio, "reject_ratio");
  o.loss = ParseOption(loss, mvpnp::kLossNames, &mvpnp::ParseLoss, "loss");
  o.loss_scale = Real(loss_scale_px, "loss_scale_px");
  o.max_iterations = static_cast<int>(Integer(max_iterations, "max_iterations", INT_MIN, INT_MAX));
  if (!initial_pose.is_none()) {
    DArr T = AsArray<DArr>(initial_pose, "initial_pose", {4, 4}, "44");
    const double* p = T.data();
    for (int i = 0; i < 16; ++i)
      if (!std::isfinite(p[i])) Fail("initial_pose", "must be finite");
    o.has_initial_pose = true;
    for (int r = 0; r < 3; ++r) {
      for (int c = 0; c < 3; ++c) o.initial_R(r, c) = p[4 * r + c];
      o.initial_t(r) = p[4 * r + 3];
    }
  }
  return o;
}

py::object InitialPose(const mvpnp::Options& o) {
  if (!o.has_initial_pose) return py::none();
  py::array_t<double> T({4, 4});
  double* p = T.mutable_data();
  for (int r = 0; r < 4; ++r)
    for (int c = 0; c < 4; ++c) p[4 * r + c] = r < 3 ? (c < 3 ? o.initial_R(r, c) : o.initial_t(r)) : (c == 3);
  return T;
}

// None for Init::kAuto, which has no name.
py::object InitName(const mvpnp::Options& o) {
  if (o.init == mvpnp::Init::kAuto) return py::none();
  return py::str(NameOf(mvpnp::kInitNames, o.init));
}

py::str Repr(const mvpnp::Options& o) {
  return py::str("PnPOptions(weighting={!r}, init={!r}, reject_ratio={!r}, loss={!r}, loss_scale_px={!r}, "
                 "initial_pose={!r}, max_iterations={!r})")
      .format(NameOf(mvpnp::kWeightingNames, o.weighting), InitName(o), o.reject_ratio,
              NameOf(mvpnp::kLossNames, o.loss), o.loss_scale, InitialPose(o), o.max_iterations);
}

using mvpnp_py::Build;
using mvpnp_py::kNumFields;

py::object ToPython(const mvpnp::Result& r) {
  py::array_t<double> R({3, 3});
  py::array_t<double> t(3);
  auto Rm = R.mutable_unchecked<2>();
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) Rm(i, j) = r.R(i, j);
    t.mutable_data()[i] = r.t(i);
  }
  const py::ssize_t V = static_cast<py::ssize_t>(r.rms_px.size());
  py::array_t<double> rms(V), scores(V);
  py::array_t<bool> used(V);
  for (py::ssize_t v = 0; v < V; ++v) {
    rms.mutable_data()[v] = r.rms_px[v];
    scores.mutable_data()[v] = r.view_scores[v];
    used.mutable_data()[v] = r.views_used[v] != 0;
  }
  py::array_t<double> cov({6, 6});
  auto Cm = cov.mutable_unchecked<2>();
  for (int i = 0; i < 6; ++i)
    for (int j = 0; j < 6; ++j) Cm(i, j) = r.cov(i, j);
  py::object values[kNumFields] = {R, t, py::float_(r.cost), rms, py::int_(r.iterations), py::bool_(r.converged),
                                   used, scores, py::str(r.init), cov};
  return Build(mvpnp_py::g_result, values);
}

mvpnp::Result Run(const double* X, int n, const std::vector<mvpnp::ViewData>& views, const mvpnp::Options& o) {
  py::gil_scoped_release release;
  return mvpnp::Solve(X, n, views, o);
}

// A Python list of the given objects.
py::list List(std::initializer_list<py::handle> items) {
  py::list l;
  for (py::handle h : items) l.append(h);
  return l;
}

// The path of every single solve: V views as lists (cov and valid: None, or one entry per view, a None
// valid entry meaning all keypoints usable), converted view by view under the names o.naming gives.
py::object SolveViews(const DArr& X, const py::list& points, const py::list& K, const py::list& T_cam_ref,
                      const py::object& cov, const py::object& valid, const mvpnp::Options& o) {
  const int n = static_cast<int>(X.shape(0));
  const py::ssize_t V = static_cast<py::ssize_t>(points.size());
  const auto name = [&](mvpnp::ViewArg arg, py::ssize_t v) {
    return mvpnp::ArgName(o.naming, arg, static_cast<int>(v));
  };
  if (V < 1) Fail("points", "at least one view is needed");
  if (static_cast<py::ssize_t>(K.size()) != V)
    Fail("K", "one matrix per view expected, got " + std::to_string(K.size()) + " for " + std::to_string(V) + " views");
  if (static_cast<py::ssize_t>(T_cam_ref.size()) != V)
    Fail("T_cam_ref", "one matrix per view expected, got " + std::to_string(T_cam_ref.size()) + " for " +
                          std::to_string(V) + " views");
  py::list covs, valids;
  if (!cov.is_none()) {
    if (!py::isinstance<py::list>(cov) && !py::isinstance<py::tuple>(cov)) Fail("cov", "expected a list, one entry per view");
    covs = py::list(cov);
    if (static_cast<py::ssize_t>(covs.size()) != V) Fail("cov", "one entry per view expected");
  }
  if (!valid.is_none()) {
    if (!py::isinstance<py::list>(valid) && !py::isinstance<py::tuple>(valid)) Fail("valid", "expected a list, one entry per view");
    valids = py::list(valid);
    if (static_cast<py::ssize_t>(valids.size()) != V) Fail("valid", "one entry per view expected");
  }
  std::vector<py::object> keep;  // the converted arrays, alive until the solve has run
  std::vector<mvpnp::ViewData> views(V);
  for (py::ssize_t v = 0; v < V; ++v) {
    DArr p = AsArray<DArr>(points[v], name(mvpnp::ViewArg::kPoints, v), {n, 2}, "N2");
    DArr k = AsArray<DArr>(K[v], name(mvpnp::ViewArg::kK, v), {3, 3}, "33");
    DArr T = AsArray<DArr>(T_cam_ref[v], name(mvpnp::ViewArg::kT, v), {4, 4}, "44");
    views[v].points = p.data();
    views[v].K = k.data();
    views[v].T_cam_ref = T.data();
    keep.push_back(p);
    keep.push_back(k);
    keep.push_back(T);
    if (!cov.is_none()) {
      DArr c = AsArray<DArr>(covs[v], name(mvpnp::ViewArg::kCov, v), {n, 2, 2}, "N22");
      views[v].cov = c.data();
      keep.push_back(c);
    }
    if (!valid.is_none() && !valids[v].is_none()) {
      BArr m = AsMask<BArr>(valids[v], name(mvpnp::ViewArg::kValid, v), {n}, "N");
      views[v].valid = reinterpret_cast<const std::uint8_t*>(m.data());
      keep.push_back(m);
    }
  }
  return ToPython(Run(X.data(), n, views, o));
}

// solve: V views given as lists; mono names the arguments as those of one view ("points", not "points[0]").
py::object SolveMulti(py::handle object_points, const py::list& points, const py::list& K, const py::list& T_cam_ref,
                      const py::object& cov, const py::object& valid, mvpnp::Options options, bool mono) {
  options.naming = mono ? mvpnp::Naming::kMono : mvpnp::Naming::kMulti;
  DArr X = AsArray<DArr>(object_points, "object_points", {-1, 3}, "N3");
  return SolveViews(X, points, K, T_cam_ref, cov, valid, options);
}

void StereoRig(double baseline, double* T_right) {
  for (int i = 0; i < 16; ++i) T_right[i] = (i % 5 == 0) ? 1.0 : 0.0;
  T_right[3] = -baseline;
}

void CheckBaseline(double b) {
  if (!std::isfinite(b) || !(b > 0.0)) Fail("baseline", "must be finite and > 0 m, got " + std::to_string(b));
}

constexpr int kMaxThreads = 4096;  // n_threads of a batch: 0 (every core) .. this
constexpr double kIdentity4[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};

// solve_stereo: the two views of a rectified pair, left = reference, T_right = [I | (-baseline, 0, 0)].
py::object SolveStereo(py::handle object_points, py::handle left_points, py::handle right_points, py::handle K,
                       py::handle baseline_m, const py::object& left_cov, const py::object& right_cov,
                       const py::object& left_valid, const py::object& right_valid, mvpnp::Options options) {
  options.naming = mvpnp::Naming::kStereo;
  const double baseline = Real(baseline_m, "baseline");
  CheckBaseline(baseline);
  DArr X = AsArray<DArr>(object_points, "object_points", {-1, 3}, "N3");
  if (left_cov.is_none() != right_cov.is_none())
    Fail(left_cov.is_none() ? "left_cov" : "right_cov", "give covariances for both views or for none");
  py::array_t<double> T_left({4, 4}, kIdentity4), T_right({4, 4});
  StereoRig(baseline, T_right.mutable_data());
  const py::object covs = left_cov.is_none() ? py::object(py::none()) : List({left_cov, right_cov});
  return SolveViews(X, List({left_points, right_points}), List({K, K}), List({T_left, T_right}), covs,
                    List({left_valid, right_valid}), options);
}

// B stereo problems. object_points (B,N,3) or (N,3); points (B,N,2); K (3,3) or (B,3,3); baseline (B,);
// covs (B,N,2,2) or None; valid (B,N) or None; initial_pose (B,4,4), (4,4) or None: when given, it
// replaces options.initial_pose in every problem (one bad pose is that problem's error, not the batch's).
py::object SolveStereoBatch(py::handle object_points, py::handle left_points, py::handle right_points,
                            py::handle K, py::handle baseline, const py::object& left_cov, const py::object& right_cov,
                            const py::object& left_valid, const py::object& right_valid,
                            const py::object& initial_pose, mvpnp::Options o, py::handle threads) {
  const int n_threads = static_cast<int>(Integer(threads, "n_threads", 0, kMaxThreads));
  o.naming = mvpnp::Naming::kStereo;
  DArr pl = AsArray<DArr>(left_points, "left_points", {-1, -1, 2}, "BN2");
  const py::ssize_t B = pl.shape(0), n = pl.shape(1);
  DArr pr = AsArray<DArr>(right_points, "right_points", {B, n, 2}, "BN2");
  const py::array Xa = py::array::ensure(object_points);  // its number of dimensions, before any conversion
  if (!Xa) {
    PyErr_Clear();
    Fail("object_points", "cannot be read as a numeric array");
  }
  const bool shared_X = Xa.ndim() == 2;
  DArr X = shared_X ? AsArray<DArr>(Xa, "object_points", {n, 3}, "N3")
                    : AsArray<DArr>(Xa, "object_points", {B, n, 3}, "BN3");
  const py::array Ka = py::array::ensure(K);
  if (!Ka) {
    PyErr_Clear();
    Fail("K", "cannot be read as a numeric array");
  }
  const bool shared_K = Ka.ndim() == 2;
  DArr k = shared_K ? AsArray<DArr>(Ka, "K", {3, 3}, "33") : AsArray<DArr>(Ka, "K", {B, 3, 3}, "B33");
  DArr base = AsArray<DArr>(baseline, "baseline", {B}, "B");
  if (left_cov.is_none() != right_cov.is_none())
    Fail(left_cov.is_none() ? "left_cov" : "right_cov", "give covariances for both views or for none");
  DArr cl, cr;
  BArr ml, mr;
  if (!left_cov.is_none()) {
    cl = AsArray<DArr>(left_cov, "left_cov", {B, n, 2, 2}, "BN22");
    cr = AsArray<DArr>(right_cov, "right_cov", {B, n, 2, 2}, "BN22");
  }
  if (!left_valid.is_none()) ml = AsMask<BArr>(left_valid, "left_valid", {B, n}, "BN");
  if (!right_valid.is_none()) mr = AsMask<BArr>(right_valid, "right_valid", {B, n}, "BN");
  DArr init_pose;
  bool shared_pose = false;
  if (!initial_pose.is_none()) {
    const py::array a = py::array::ensure(initial_pose);
    if (!a) {
      PyErr_Clear();
      Fail("initial_pose", "cannot be read as a numeric array");
    }
    shared_pose = a.ndim() == 2;
    init_pose = shared_pose ? AsArray<DArr>(a, "initial_pose", {4, 4}, "44")
                            : AsArray<DArr>(a, "initial_pose", {B, 4, 4}, "B44");
  }

  std::vector<double> T_right(16 * B);
  std::vector<mvpnp::BatchProblem> problems(B);
  std::vector<std::string> errors;
  std::vector<mvpnp::Result> results;
  {
    const double* bp = base.data();
    for (py::ssize_t b = 0; b < B; ++b) {
      StereoRig(bp[b], &T_right[16 * b]);
      mvpnp::BatchProblem& p = problems[b];
      p.object_points = X.data() + (shared_X ? 0 : b * n * 3);
      p.views.resize(2);
      for (int v = 0; v < 2; ++v) {
        mvpnp::ViewData& d = p.views[v];
        d.points = (v == 0 ? pl : pr).data() + b * n * 2;
        d.K = k.data() + (shared_K ? 0 : 9 * b);
        d.T_cam_ref = v == 0 ? kIdentity4 : &T_right[16 * b];
        if (!left_cov.is_none()) d.cov = (v == 0 ? cl : cr).data() + b * n * 4;
        const bool has_m = v == 0 ? !left_valid.is_none() : !right_valid.is_none();
        if (has_m) d.valid = reinterpret_cast<const std::uint8_t*>((v == 0 ? ml : mr).data()) + b * n;
      }
      if (!initial_pose.is_none()) p.initial_pose = init_pose.data() + (shared_pose ? 0 : 16 * b);
    }
    py::gil_scoped_release release;
    // Bad baselines become per-problem errors, like every other bad input.
    mvpnp::SolveBatch(problems, static_cast<int>(n), o, n_threads, &results, &errors);
    for (py::ssize_t b = 0; b < B; ++b)
      if (!(std::isfinite(bp[b]) && bp[b] > 0.0)) {
        results[b] = mvpnp::Result();
        errors[b] = "baseline: must be finite and > 0 m, got " + std::to_string(bp[b]);
      }
  }
  py::array_t<double> R({B, py::ssize_t(3), py::ssize_t(3)}), t({B, py::ssize_t(3)}), cost(B),
      rms({B, py::ssize_t(2)}), scores({B, py::ssize_t(2)}), covs({B, py::ssize_t(6), py::ssize_t(6)});
  py::array_t<int> iterations(B);
  py::array_t<bool> converged(B), used({B, py::ssize_t(2)});
  double* Rp = R.mutable_data();
  double* tp = t.mutable_data();
  double* rp = rms.mutable_data();
  double* sp = scores.mutable_data();
  bool* up = used.mutable_data();
  double* cp = covs.mutable_data();
  py::list err;
  const double nan = std::numeric_limits<double>::quiet_NaN();
  for (py::ssize_t b = 0; b < B; ++b) {
    const mvpnp::Result& r = results[b];
    const bool ok = errors[b].empty();
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) Rp[9 * b + 3 * i + j] = ok ? r.R(i, j) : nan;
      tp[3 * b + i] = ok ? r.t(i) : nan;
    }
    cost.mutable_data()[b] = ok ? r.cost : nan;
    for (int v = 0; v < 2; ++v) {
      rp[2 * b + v] = ok ? r.rms_px[v] : nan;
      sp[2 * b + v] = ok ? r.view_scores[v] : nan;
      up[2 * b + v] = ok && r.views_used[v] != 0;
    }
    for (int i = 0; i < 36; ++i) cp[36 * b + i] = ok ? r.cov(i / 6, i % 6) : nan;
    iterations.mutable_data()[b] = ok ? r.iterations : 0;
    converged.mutable_data()[b] = ok && r.converged;
    err.append(py::str(errors[b]));
  }
  py::object values[kNumFields] = {R, t, cost, rms, iterations, converged, used, scores,
                                   py::module_::import("numpy").attr("array")(err, "dtype"_a = "str"), covs};
  return Build(mvpnp_py::g_batch, values);
}

py::tuple ClassicPnP(py::handle object_points, py::handle points, py::handle K, bool four_point) {
  DArr X = AsArray<DArr>(object_points, "object_points", {four_point ? 4 : -1, 3}, "N3");
  const py::ssize_t n = X.shape(0);
  DArr p = AsArray<DArr>(points, "points", {n, 2}, "N2");
  DArr k = AsArray<DArr>(K, "K", {3, 3}, "33");
  if (n < 4) Fail("object_points", "EPnP needs >= 4 points, got " + std::to_string(n));
  for (py::ssize_t i = 0; i < 3 * n; ++i)
    if (!std::isfinite(X.data()[i])) Fail("object_points", "must be finite");
  for (py::ssize_t i = 0; i < 2 * n; ++i)
    if (!std::isfinite(p.data()[i])) Fail("points", "must be finite");
  Eigen::Matrix3d Km;
  for (int i = 0; i < 9; ++i) Km(i / 3, i % 3) = k.data()[i];
  if (!Km.allFinite() || !(Km(0, 0) > 0) || !(Km(1, 1) > 0) || Km(2, 0) != 0 || Km(2, 1) != 0 || Km(2, 2) != 1)
    Fail("K", "must be finite, upper triangular with positive focal lengths and last row (0, 0, 1)");
  Eigen::Matrix3d R;
  Eigen::Vector3d t;
  bool ok;
  {
    py::gil_scoped_release release;
    ok = four_point ? mvpnp::P3P4(X.data(), p.data(), Km, &R, &t)
                    : mvpnp::Epnp(X.data(), p.data(), static_cast<int>(n), Km, &R, &t);
  }
  if (!ok) Fail("object_points", four_point ? "no P3P solution" : "degenerate configuration: EPnP failed");
  py::array_t<double> Ra({3, 3}), ta(3);
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) Ra.mutable_data()[3 * i + j] = R(i, j);
    ta.mutable_data()[i] = t(i);
  }
  return py::make_tuple(Ra, ta);
}

}  // namespace

namespace mvpnp_py {
void BindVoting(py::module_& m);  // voting_bindings.cpp
}

PYBIND11_MODULE(_mvpnp, m) {
  m.doc() = "Ceres multi-view PnP solver (use the wrappers in mvpvnet.pnp).";
  py::register_exception_translator([](std::exception_ptr p) {
    try {
      if (p) std::rethrow_exception(p);
    } catch (const mvpnp::InputError& e) {
      PyErr_SetString(PyExc_ValueError, e.what());
    }
  });
  m.def("version", &mvpnp::version);
  m.attr("WEIGHTINGS") = Names(mvpnp::kWeightingNames);
  m.attr("INITS") = Names(mvpnp::kInitNames);
  m.attr("LOSSES") = Names(mvpnp::kLossNames);
  m.def(
      "set_result_classes",
      [](py::handle single, py::handle batch) {
        mvpnp_py::g_result = mvpnp_py::Register(single, mvpnp_py::kResultFields, "single");
        mvpnp_py::g_batch = mvpnp_py::Register(batch, mvpnp_py::kBatchFields, "batch");
      },
      "single"_a, "batch"_a, "Registers the NamedTuple classes that results are returned in (fields matched by name).");

  const mvpnp::Options defaults;
  py::class_<mvpnp::Options>(m, "PnPOptions",
                             "The settings of a solve (option names as in WEIGHTINGS / INITS / LOSSES, init=None: "
                             "chosen by the solver). Read-only; ranges are checked when a solve runs.")
      .def(py::init(&MakeOptions), py::kw_only(), "weighting"_a = NameOf(mvpnp::kWeightingNames, defaults.weighting),
           "init"_a = py::none(), "reject_ratio"_a = defaults.reject_ratio,
           "loss"_a = NameOf(mvpnp::kLossNames, defaults.loss), "loss_scale_px"_a = defaults.loss_scale,
           "initial_pose"_a = py::none(), "max_iterations"_a = defaults.max_iterations)
      .def_property_readonly("weighting",
                             [](const mvpnp::Options& o) { return NameOf(mvpnp::kWeightingNames, o.weighting); })
      .def_property_readonly("init", &InitName)
      .def_property_readonly("reject_ratio", [](const mvpnp::Options& o) { return o.reject_ratio; })
      .def_property_readonly("loss", [](const mvpnp::Options& o) { return NameOf(mvpnp::kLossNames, o.loss); })
      .def_property_readonly("loss_scale_px", [](const mvpnp::Options& o) { return o.loss_scale; })
      .def_property_readonly("initial_pose", &InitialPose, "(4, 4) reference camera <- object, or None")
      .def_property_readonly("max_iterations", [](const mvpnp::Options& o) { return o.max_iterations; })
      .def("__repr__", &Repr);

  m.def("solve", &SolveMulti, "object_points"_a, "points"_a, "K"_a, "T_cam_ref"_a, py::kw_only(), "cov"_a = py::none(),
        "valid"_a = py::none(), "options"_a, "mono"_a = false,
        "V views: lists of (N, 2) points, (3, 3) K, (4, 4) T_cam_ref; cov / valid None or one entry per view.");
  m.def("solve_stereo", &SolveStereo, "object_points"_a, "left_points"_a, "right_points"_a, "K"_a, "baseline"_a,
        py::kw_only(), "left_cov"_a = py::none(), "right_cov"_a = py::none(), "left_valid"_a = py::none(),
        "right_valid"_a = py::none(), "options"_a,
        "A rectified pair: the two views of solve, pose in the left camera.");
  m.def("solve_stereo_batch", &SolveStereoBatch, "object_points"_a, "left_points"_a, "right_points"_a, "K"_a,
        "baseline"_a, py::kw_only(), "left_cov"_a = py::none(), "right_cov"_a = py::none(), "left_valid"_a = py::none(),
        "right_valid"_a = py::none(), "initial_pose"_a = py::none(), "options"_a, "n_threads"_a = 0,
        "B stereo problems without the GIL; initial_pose (4, 4) shared or (B, 4, 4). n_threads 0: every core.");
  m.def("epnp", [](py::handle X, py::handle p, py::handle K) { return ClassicPnP(X, p, K, false); },
        "object_points"_a, "points"_a, "K"_a);
  m.def("p3p4", [](py::handle X, py::handle p, py::handle K) { return ClassicPnP(X, p, K, true); },
        "object_points"_a, "points"_a, "K"_a);
  py::module_ voting = m.def_submodule("voting", "CPU kernels of RANSAC voting (cpp/voting/voting.h).");
  mvpnp_py::BindVoting(voting);
}

// pybind11 face of the multi-view PnP library. Options are passed by name (the tables in mvpnp.h,
// exported as WEIGHTINGS / INITS / LOSSES); results come back as the named classes Result and
// BatchResult. Every array is checked (shape, dtype conversion) before the solver runs, and
// mvpnp::InputError becomes ValueError.
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <Eigen/Core>
#include <initializer_list>
#include <string>
#include <vector>

#include "mvpnp.h"
#include "py_arrays.h"
#include "py_results.h"

namespace py = pybind11;
using namespace pybind11::literals;

namespace {

using mvpnp_py::AsArray;
using mvpnp_py::BArr;
using mvpnp_py::DArr;
using mvpnp_py::Fail;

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

mvpnp::Options MakeOptions(py::handle weighting, py::handle init, double reject_ratio, py::handle loss,
                           double loss_scale, py::handle initial_pose, int max_iterations, mvpnp::Naming naming,
                           std::vector<py::object>* keep) {
  mvpnp::Options o;
  o.weighting = ParseOption(weighting, mvpnp::kWeightingNames, &mvpnp::ParseWeighting, "weighting");
  o.init = init.is_none() ? mvpnp::Init::kAuto : ParseOption(init, mvpnp::kInitNames, &mvpnp::ParseInit, "init");
  o.reject_ratio = reject_ratio;
  o.loss = ParseOption(loss, mvpnp::kLossNames, &mvpnp::ParseLoss, "loss");
  o.loss_scale = loss_scale;
  o.max_iterations = max_iterations;
  o.naming = naming;
  if (!initial_pose.is_none()) {
    DArr T = AsArray<DArr>(initial_pose, "initial_pose", {4, 4}, "44");
    keep->push_back(T);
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

// N views given as Python lists.
py::object SolveMulti(py::handle object_points, py::list points, py::list K, py::list T_cam_ref, py::object cov,
                      py::object valid, py::handle weighting, py::handle init, double reject_ratio, py::handle loss,
                      double loss_scale, py::object initial_pose, int max_iterations, bool mono) {
  std::vector<py::object> keep;
  const auto nm = mono ? mvpnp::Naming::kMono : mvpnp::Naming::kMulti;
  mvpnp::Options o =
      MakeOptions(weighting, init, reject_ratio, loss, loss_scale, initial_pose, max_iterations, nm, &keep);
  DArr X = AsArray<DArr>(object_points, "object_points", {-1, 3}, "N3");
  const int n = static_cast<int>(X.shape(0));
  const py::ssize_t V = static_cast<py::ssize_t>(points.size());
  const auto name = [&](const char* base, py::ssize_t v) {
    return nm == mvpnp::Naming::kMono ? std::string(base) : std::string(base) + "[" + std::to_string(v) + "]";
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
  std::vector<mvpnp::ViewData> views(V);
  for (py::ssize_t v = 0; v < V; ++v) {
    DArr p = AsArray<DArr>(points[v], name("points", v), {n, 2}, "N2");
    DArr k = AsArray<DArr>(K[v], name("K", v), {3, 3}, "33");
    DArr T = AsArray<DArr>(T_cam_ref[v], name("T_cam_ref", v), {4, 4}, "44");
    views[v].points = p.data();
    views[v].K = k.data();
    views[v].T_cam_ref = T.data();
    keep.push_back(p);
    keep.push_back(k);
    keep.push_back(T);
    if (!cov.is_none()) {
      DArr c = AsArray<DArr>(covs[v], name("cov", v), {n, 2, 2}, "N22");
      views[v].cov = c.data();
      keep.push_back(c);
    }
    if (!valid.is_none() && !valids[v].is_none()) {
      BArr m = AsArray<BArr>(valids[v], name("valid", v), {n}, "N");
      views[v].valid = reinterpret_cast<const std::uint8_t*>(m.data());
      keep.push_back(m);
    }
  }
  return ToPython(Run(X.data(), n, views, o));
}

void StereoRig(double baseline, double* T_right) {
  for (int i = 0; i < 16; ++i) T_right[i] = (i % 5 == 0) ? 1.0 : 0.0;
  T_right[3] = -baseline;
}

void CheckBaseline(double b) {
  if (!std::isfinite(b) || !(b > 0.0)) Fail("baseline", "must be finite and > 0 m, got " + std::to_string(b));
}

constexpr double kIdentity4[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};

py::object SolveStereo(py::handle object_points, py::handle left_points, py::handle right_points, py::handle K,
                       double baseline, py::object left_cov, py::object right_cov, py::object left_valid,
                       py::object right_valid, py::handle weighting, py::handle init, double reject_ratio,
                       py::handle loss, double loss_scale, py::object initial_pose, int max_iterations) {
  std::vector<py::object> keep;
  mvpnp::Options o = MakeOptions(weighting, init, reject_ratio, loss, loss_scale, initial_pose, max_iterations,
                                 mvpnp::Naming::kStereo, &keep);
  CheckBaseline(baseline);
  DArr X = AsArray<DArr>(object_points, "object_points", {-1, 3}, "N3");
  const int n = static_cast<int>(X.shape(0));
  DArr pl = AsArray<DArr>(left_points, "left_points", {n, 2}, "N2");
  DArr pr = AsArray<DArr>(right_points, "right_points", {n, 2}, "N2");
  DArr k = AsArray<DArr>(K, "K", {3, 3}, "33");
  if (left_cov.is_none() != right_cov.is_none())
    Fail(left_cov.is_none() ? "left_cov" : "right_cov", "give covariances for both views or for none");
  double T_right[16];
  StereoRig(baseline, T_right);
  std::vector<mvpnp::ViewData> views(2);
  views[0].points = pl.data();
  views[1].points = pr.data();
  views[0].K = views[1].K = k.data();
  views[0].T_cam_ref = kIdentity4;
  views[1].T_cam_ref = T_right;
  if (!left_cov.is_none()) {
    DArr cl = AsArray<DArr>(left_cov, "left_cov", {n, 2, 2}, "N22");
    DArr cr = AsArray<DArr>(right_cov, "right_cov", {n, 2, 2}, "N22");
    views[0].cov = cl.data();
    views[1].cov = cr.data();
    keep.push_back(cl);
    keep.push_back(cr);
  }
  if (!left_valid.is_none()) {
    BArr m = AsArray<BArr>(left_valid, "left_valid", {n}, "N");
    views[0].valid = reinterpret_cast<const std::uint8_t*>(m.data());
    keep.push_back(m);
  }
  if (!right_valid.is_none()) {
    BArr m = AsArray<BArr>(right_valid, "right_valid", {n}, "N");
    views[1].valid = reinterpret_cast<const std::uint8_t*>(m.data());
    keep.push_back(m);
  }
  return ToPython(Run(X.data(), n, views, o));
}

// B stereo problems. object_points (B,N,3) or (N,3); points (B,N,2); K (3,3) or (B,3,3); baseline (B,);
// covs (B,N,2,2) or None; valid (B,N) or None; initial_pose (B,4,4), (4,4) or None.
py::object SolveStereoBatch(py::handle object_points, py::handle left_points, py::handle right_points,
                            py::handle K, py::handle baseline, py::object left_cov, py::object right_cov,
                            py::object left_valid, py::object right_valid, py::handle weighting, py::handle init,
                            double reject_ratio, py::handle loss, double loss_scale, py::object initial_pose,
                            int max_iterations, int n_threads) {
  std::vector<py::object> keep;
  mvpnp::Options o = MakeOptions(weighting, init, reject_ratio, loss, loss_scale, py::none(), max_iterations,
                                 mvpnp::Naming::kStereo, &keep);
  DArr pl = AsArray<DArr>(left_points, "left_points", {-1, -1, 2}, "BN2");
  const py::ssize_t B = pl.shape(0), n = pl.shape(1);
  DArr pr = AsArray<DArr>(right_points, "right_points", {B, n, 2}, "BN2");
  DArr Xa = DArr::ensure(object_points);
  if (!Xa) {
    PyErr_Clear();
    Fail("object_points", "cannot be read as a numeric array");
  }
  const bool shared_X = Xa.ndim() == 2;
  DArr X = shared_X ? AsArray<DArr>(Xa, "object_points", {n, 3}, "N3")
                    : AsArray<DArr>(Xa, "object_points", {B, n, 3}, "BN3");
  DArr Ka = DArr::ensure(K);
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
  if (!left_valid.is_none()) ml = AsArray<BArr>(left_valid, "left_valid", {B, n}, "BN");
  if (!right_valid.is_none()) mr = AsArray<BArr>(right_valid, "right_valid", {B, n}, "BN");
  DArr init_pose;
  bool shared_pose = false;
  if (!initial_pose.is_none()) {
    DArr a = DArr::ensure(initial_pose);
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
      "Registers the NamedTuple classes that results are returned in (fields matched by name).");
  m.def("solve", &SolveMulti);
  m.def("solve_stereo", &SolveStereo);
  m.def("solve_stereo_batch", &SolveStereoBatch);
  m.def("epnp", [](py::handle X, py::handle p, py::handle K) { return ClassicPnP(X, p, K, false); });
  m.def("p3p4", [](py::handle X, py::handle p, py::handle K) { return ClassicPnP(X, p, K, true); });
  py::module_ voting = m.def_submodule("voting", "CPU kernels of RANSAC voting (cpp/voting.h).");
  mvpnp_py::BindVoting(voting);
}

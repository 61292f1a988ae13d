// pybind11 face of the voting kernels (cpp/voting/voting.h): float32 arrays in, the GIL released while the
// loops run. mvpvnet.voting.kernels calls these for backend="cpp". Every argument is checked before a
// loop reads memory by it: shapes, kinds of number, masks of 0 / 1, pixel indices and counts in range,
// finite random numbers in [0, 1], scalars of the right type and range (InputError: ValueError naming it).
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <algorithm>
#include <climits>
#include <cmath>
#include <cstdio>
#include <string>

#include "python/py_arrays.h"
#include "voting/voting.h"

namespace py = pybind11;
using namespace pybind11::literals;

namespace mvpnp_py {
namespace {

using FArr = py::array_t<float, py::array::c_style | py::array::forcecast>;
using DArr = py::array_t<double, py::array::c_style | py::array::forcecast>;
using IArr = py::array_t<int32_t, py::array::c_style | py::array::forcecast>;
using LArr = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;
using UArr = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;

// The kernels index with int, 2 * d included: a dimension above this is refused.
constexpr py::ssize_t kMaxDim = py::ssize_t{1} << 30;
constexpr int kMaxThreads = 4096;
constexpr int kMaxIterations = 1000;  // refinement steps

std::string Num(double x) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.6g", x);
  return buf;
}

int Dim(py::ssize_t d, const char* name) {
  if (d > kMaxDim) Fail(name, "dimension " + std::to_string(d) + " is too large (at most 2^30)");
  return static_cast<int>(d);
}

// count (B,): every entry in [0, P].
void CheckCounts(const LArr& count, int P) {
  for (py::ssize_t b = 0; b < count.size(); ++b)
    if (count.data()[b] < 0 || count.data()[b] > P)
      Fail("count", "expected 0.." + std::to_string(P) + " pixels per image, got " + std::to_string(count.data()[b]));
}

// Every value finite (and, with a range, in [lo, hi]).
template <class A>
void CheckFinite(const A& a, const char* name, double lo = -INFINITY, double hi = INFINITY) {
  const auto* p = a.data();
  for (py::ssize_t i = 0; i < a.size(); ++i)
    if (!(std::isfinite(static_cast<double>(p[i])) && p[i] >= lo && p[i] <= hi))
      Fail(name, std::isfinite(lo) ? "expected finite values in [" + Num(lo) + ", " + Num(hi) + "], got " + Num(p[i])
                                   : "must be finite, got " + Num(p[i]));
}

// A float scalar in [lo, hi] (finite unless hi is inf).
float Scalar(py::handle h, const char* name, double lo, double hi) {
  const double x = Real(h, name);
  if (!(x >= lo && x <= hi))
    Fail(name, "expected a number in [" + Num(lo) + ", " + Num(hi) + "], got " + Num(x));
  return static_cast<float>(x);
}

int Threads(py::handle h) { return static_cast<int>(Integer(h, "threads", 0, kMaxThreads)); }

// (uv (B, 2, P), direction (B, K, 2, P), usable (B, K, P), count (B,)) of VotePixels, checked: P >= 1 (the
// kernels read pixel 0 of an empty image), counts in [0, P].
struct Pixels {
  FArr uv, direction;
  UArr usable;
  LArr count;
  int B, K, P;
};

Pixels AsPixels(py::handle uv, py::handle direction, py::handle usable, py::handle count) {
  Pixels px;
  px.uv = AsArray<FArr>(uv, "uv", {-1, 2, -1}, "B2P");
  px.B = Dim(px.uv.shape(0), "uv");
  px.P = Dim(px.uv.shape(2), "uv");
  if (px.P < 1) Fail("uv", "expected (B, 2, P) with P >= 1 pixels, got " + ShapeStr(px.uv));
  px.direction = AsArray<FArr>(direction, "direction", {px.B, -1, 2, px.P}, "BK2P");
  px.K = Dim(px.direction.shape(1), "direction");
  if (static_cast<py::ssize_t>(px.B) * px.K > kMaxDim) Fail("direction", "too many images x keypoints");
  px.usable = AsMask<UArr>(usable, "usable", {px.B, px.K, px.P}, "BKP");
  px.count = AsArray<LArr>(count, "count", {px.B}, "B");
  CheckCounts(px.count, px.P);
  return px;
}

// The vector field (B, K, 2, H, W) float32, read in place through its strides; one whose strides are not
// whole elements (a field of a structured array) is copied.
py::array_t<float> AsField(py::handle h) {
  const py::array raw = RawArray(h, "vector_field", {-1, -1, -1, -1, -1}, "BK2HW");
  if (!std::strchr("iuf", raw.dtype().kind())) Fail("vector_field", "expected real numbers, got " + KindName(raw.dtype().kind()));
  py::array_t<float> f = py::array_t<float, py::array::forcecast>::ensure(raw);
  for (int i = 0; i < 5; ++i)
    if (f.strides(i) % static_cast<py::ssize_t>(sizeof(float)) != 0) return FArr::ensure(f);
  return f;
}

py::tuple GatherVotes(py::handle idx, py::handle count, py::handle vector_field) {
  LArr ix = AsArray<LArr>(idx, "idx", {-1, -1}, "BP");
  const int B = Dim(ix.shape(0), "idx"), P = Dim(ix.shape(1), "idx");
  LArr cnt = AsArray<LArr>(count, "count", {B}, "B");
  CheckCounts(cnt, P);
  const py::array_t<float> field = AsField(vector_field);
  if (field.shape(0) != B || field.shape(2) != 2)
    Fail("vector_field", "expected shape (" + std::to_string(B) + ", K, 2, H, W), got " + ShapeStr(field));
  const int K = Dim(field.shape(1), "vector_field"), H = Dim(field.shape(3), "vector_field"),
            W = Dim(field.shape(4), "vector_field");
  if (static_cast<py::ssize_t>(B) * K > kMaxDim) Fail("vector_field", "too many images x keypoints");
  int64_t st[5];
  for (int i = 0; i < 5; ++i) st[i] = field.strides(i) / static_cast<int64_t>(sizeof(float));
  for (py::ssize_t i = 0; i < ix.size(); ++i)
    if (ix.data()[i] < 0 || ix.data()[i] >= static_cast<int64_t>(H) * W) Fail("idx", "pixel index out of the image");
  FArr uv({B, 2, P}), centre({B, 2}), direction({B, K, 2, P});
  UArr usable({B, K, P});
  {
    py::gil_scoped_release release;
    mvpnp::voting::GatherVotes(ix.data(), cnt.data(), B, P, field.data(), st, K, W, uv.mutable_data(),
                               centre.mutable_data(), direction.mutable_data(), usable.mutable_data());
  }
  return py::make_tuple(uv, centre, direction, usable);
}

LArr CountObjectPixels(py::handle mask) {
  UArr m = AsMask<UArr>(mask, "mask", {-1, -1}, "BM");
  LArr count({m.shape(0)});
  mvpnp::voting::CountObjectPixels(m.data(), Dim(m.shape(0), "mask"), m.shape(1), count.mutable_data());
  return count;
}

py::tuple SamplePixels(py::handle mask, py::handle keys, py::handle max_pixels, py::handle vector_field) {
  UArr m = AsMask<UArr>(mask, "mask", {-1, -1}, "BM");
  const int B = Dim(m.shape(0), "mask");
  const int64_t HW = m.shape(1);
  FArr k = AsArray<FArr>(keys, "keys", {-1}, "N");
  CheckFinite(k, "keys");  // the selection orders by key: NaN has no order
  // more kept pixels than an image has would only be padding
  const int P = static_cast<int>(Integer(max_pixels, "max_pixels", 1, std::max<int64_t>(std::min<int64_t>(HW, INT_MAX), 1)));
  const py::array_t<float> field = AsField(vector_field);
  if (field.shape(0) != B || field.shape(2) != 2 || field.shape(3) * field.shape(4) != HW)
    Fail("vector_field", "expected shape (" + std::to_string(B) + ", K, 2, H, W) with H * W = " + std::to_string(HW) +
                             ", got " + ShapeStr(field));
  LArr idx({B, P}), count({B});
  bool keys_fit;
  {
    py::gil_scoped_release release;
    keys_fit = mvpnp::voting::SelectPixels(m.data(), k.data(), k.shape(0), B, HW, P, idx.mutable_data(),
                                           count.mutable_data());
  }
  if (!keys_fit) Fail("keys", "expected one key per object pixel, got " + std::to_string(k.shape(0)));
  py::tuple g = GatherVotes(idx, count, field);
  return py::make_tuple(g[0], g[1], g[2], g[3], count);
}

FArr ConePlanes(py::handle uv, py::handle direction, py::handle usable, py::handle count, py::handle tan_half_h) {
  Pixels px = AsPixels(uv, direction, usable, count);
  const float tan_half = Scalar(tan_half_h, "tan_half", 0.0, 1e30);  // tan of a half-angle in [0, 90) degrees
  FArr planes({px.B * px.K, 3, 2 * px.P});
  {
    py::gil_scoped_release release;
    mvpnp::voting::ConePlanes(px.uv.data(), px.direction.data(), px.usable.data(), px.B, px.K, px.P, tan_half,
                              planes.mutable_data());
  }
  return planes;
}

py::tuple DrawHypotheses(py::handle uv, py::handle direction, py::handle usable, py::handle count, py::handle r,
                         py::handle parallel_sin_h, py::handle far_px_h) {
  Pixels px = AsPixels(uv, direction, usable, count);
  FArr rr = AsArray<FArr>(r, "r", {px.B * px.K, -1, 2}, "QN2");
  const int N = Dim(rr.shape(1), "r");
  CheckFinite(rr, "r", 0.0, 1.0);  // r * count picks the pixels: out of [0, 1] it reads outside them
  const float parallel_sin = Scalar(parallel_sin_h, "parallel_sin", 0.0, 1.0);
  const float far_px = Scalar(far_px_h, "far_px", 0.0, INFINITY);
  FArr points({px.B * px.K, 2, N});
  UArr ok({px.B * px.K, N});
  {
    py::gil_scoped_release release;
    mvpnp::voting::DrawHypotheses(px.uv.data(), px.direction.data(), px.usable.data(), px.count.data(), px.B, px.K,
                                  px.P, rr.data(), N, parallel_sin, far_px, points.mutable_data(), ok.mutable_data());
  }
  return py::make_tuple(points, ok);
}

FArr Planes(py::handle planes, int* Q, int* P) {
  FArr a = AsArray<FArr>(planes, "planes", {-1, 3, -1}, "Q3M");
  if (a.shape(2) % 2 != 0 || a.shape(2) == 0) Fail("planes", "expected (Q, 3, 2P) with P >= 1, got " + ShapeStr(a));
  *Q = Dim(a.shape(0), "planes");
  *P = Dim(a.shape(2) / 2, "planes");
  return a;
}

IArr CountInliers(py::handle planes, py::handle points, py::handle threads_h) {
  int Q, P;
  FArr pl = Planes(planes, &Q, &P);
  FArr pt = AsArray<FArr>(points, "points", {Q, 2, -1}, "Q2N");
  const int N = Dim(pt.shape(2), "points");
  const int threads = Threads(threads_h);
  IArr counts({Q, N});
  {
    py::gil_scoped_release release;
    mvpnp::voting::CountInliers(pl.data(), pt.data(), Q, P, N, counts.mutable_data(), threads);
  }
  return counts;
}

DArr RefineKeypoints(py::handle uv, py::handle direction, py::handle planes, py::handle x, py::handle iterations_h,
                     py::handle threads_h) {
  int Q, P;
  FArr pl = Planes(planes, &Q, &P);
  FArr u = AsArray<FArr>(uv, "uv", {-1, 2, P}, "B2P");
  const int B = Dim(u.shape(0), "uv");
  if (B == 0 || Q % B != 0) Fail("planes", "expected B * K = " + std::to_string(Q) + " problems for B = " + std::to_string(B));
  const int K = Q / B;
  FArr d = AsArray<FArr>(direction, "direction", {B, K, 2, P}, "BK2P");
  DArr x0 = AsArray<DArr>(x, "x", {Q, 2}, "Q2");
  CheckFinite(x0, "x");
  const int iterations = static_cast<int>(Integer(iterations_h, "iterations", 0, kMaxIterations));
  const int threads = Threads(threads_h);
  DArr out({Q, 2});
  std::copy(x0.data(), x0.data() + 2 * Q, out.mutable_data());
  {
    py::gil_scoped_release release;
    mvpnp::voting::RefineKeypoints(u.data(), d.data(), pl.data(), B, K, P, iterations, out.mutable_data(), threads);
  }
  return out;
}

py::tuple HypothesisDistribution(py::handle points, py::handle weights, py::handle topk_h) {
  FArr pt = AsArray<FArr>(points, "points", {-1, 2, -1}, "Q2N");
  const int Q = Dim(pt.shape(0), "points"), N = Dim(pt.shape(2), "points");
  // inlier counts: a count that int32 does not hold is refused, not wrapped
  const LArr wl = AsArray<LArr>(weights, "weights", {Q, N}, "QN");
  CheckFinite(wl, "weights", 0.0, INT_MAX);
  const IArr w = IArr::ensure(wl);
  const int topk = static_cast<int>(Integer(topk_h, "topk", INT_MIN, INT_MAX));
  DArr mean({Q, 2}), cov({Q, 2, 2}), wsum({Q});
  {
    py::gil_scoped_release release;
    mvpnp::voting::HypothesisDistribution(pt.data(), w.data(), Q, N, topk, mean.mutable_data(), cov.mutable_data(),
                                          wsum.mutable_data());
  }
  return py::make_tuple(mean, cov, wsum);
}

}  // namespace

void BindVoting(py::module_& m) {
  m.def("gather_votes", &GatherVotes, "idx"_a, "count"_a, "vector_field"_a,
        "(uv (B, 2, P), centre (B, 2), direction (B, K, 2, P), usable (B, K, P)) of pixels idx (B, P) int64.");
  m.def("count_object_pixels", &CountObjectPixels, "mask"_a, "(B,) int64 nonzero entries of each row of mask (B, M) uint8.");
  m.def("sample_pixels", &SamplePixels, "mask"_a, "keys"_a, py::kw_only(), "max_pixels"_a, "vector_field"_a,
        "(uv, centre, direction, usable, count) of the kept pixels: mask (B, H*W) uint8, one key per object pixel.");
  m.def("hypothesis_distribution", &HypothesisDistribution, "points"_a, "weights"_a, py::kw_only(), "topk"_a,
        "(mean (Q, 2), cov (Q, 2, 2), weight_sum (Q,)) float64 of the topk best hypotheses (topk <= 0: all).");
  m.def("cone_planes", &ConePlanes, "uv"_a, "direction"_a, "usable"_a, "count"_a, py::kw_only(), "tan_half"_a,
        "(B * K, 3, 2P) float32 half-planes of the inlier cones.");
  m.def("draw_hypotheses", &DrawHypotheses, "uv"_a, "direction"_a, "usable"_a, "count"_a, "r"_a,
        py::kw_only(), "parallel_sin"_a, "far_px"_a, "(points (Q, 2, N) float32, ok (Q, N) uint8) from uniform numbers r (Q, N, 2).");
  m.def("count_inliers", &CountInliers, "planes"_a, "points"_a, py::kw_only(), "threads"_a = 1,
        "(Q, N) int32 inlier counts of points (Q, 2, N) against cone planes (Q, 3, 2P).");
  m.def("refine_keypoints", &RefineKeypoints, "uv"_a, "direction"_a, "planes"_a, "x"_a, py::kw_only(), "iterations"_a,
        "threads"_a = 1, "Refined (Q, 2) float64 points: uv (B, 2, P), direction (B, K, 2, P), planes (Q, 3, 2P).");
}

}  // namespace mvpnp_py

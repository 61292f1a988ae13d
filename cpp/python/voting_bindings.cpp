// pybind11 face of the voting kernels (cpp/voting/voting.h): float32 arrays in, checked shapes, the GIL
// released while the loops run. mvpvnet.voting.kernels calls these for backend="cpp".
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>

#include <string>

#include "python/py_arrays.h"
#include "voting/voting.h"

namespace py = pybind11;
using namespace pybind11::literals;

namespace mvpnp_py {
namespace {

using FArr = py::array_t<float, py::array::c_style | py::array::forcecast>;
using DArr = py::array_t<double, py::array::c_style | py::array::forcecast>;
using IArr = py::array_t<int32_t, py::array::c_style>;
using LArr = py::array_t<int64_t, py::array::c_style | py::array::forcecast>;
using UArr = py::array_t<uint8_t, py::array::c_style | py::array::forcecast>;

// (uv (B, 2, P), direction (B, K, 2, P), usable (B, K, P), count (B,)) of VotePixels, checked.
struct Pixels {
  FArr uv, direction;
  UArr usable;
  LArr count;
  int B, K, P;
};

Pixels AsPixels(py::handle uv, py::handle direction, py::handle usable, py::handle count) {
  Pixels px;
  px.uv = AsArray<FArr>(uv, "uv", {-1, 2, -1}, "B2P");
  px.B = static_cast<int>(px.uv.shape(0));
  px.P = static_cast<int>(px.uv.shape(2));
  px.direction = AsArray<FArr>(direction, "direction", {px.B, -1, 2, px.P}, "BK2P");
  px.K = static_cast<int>(px.direction.shape(1));
  px.usable = AsArray<UArr>(usable, "usable", {px.B, px.K, px.P}, "BKP");
  px.count = AsArray<LArr>(count, "count", {px.B}, "B");
  return px;
}

py::tuple GatherVotes(py::handle idx, py::handle count, py::array_t<float> field) {
  LArr ix = AsArray<LArr>(idx, "idx", {-1, -1}, "BP");
  const int B = static_cast<int>(ix.shape(0)), P = static_cast<int>(ix.shape(1));
  LArr cnt = AsArray<LArr>(count, "count", {B}, "B");
  if (field.ndim() != 5 || field.shape(0) != B || field.shape(2) != 2)
    Fail("vector_field", "expected shape (" + std::to_string(B) + ", K, 2, H, W), got " + ShapeStr(field));
  const int K = static_cast<int>(field.shape(1)), H = static_cast<int>(field.shape(3)), W = static_cast<int>(field.shape(4));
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
  UArr m = AsArray<UArr>(mask, "mask", {-1, -1}, "BM");
  LArr count({m.shape(0)});
  mvpnp::voting::CountObjectPixels(m.data(), static_cast<int>(m.shape(0)), m.shape(1), count.mutable_data());
  return count;
}

py::tuple SamplePixels(py::handle mask, py::handle keys, int P, py::array_t<float> field) {
  UArr m = AsArray<UArr>(mask, "mask", {-1, -1}, "BM");
  const int B = static_cast<int>(m.shape(0));
  const int64_t HW = m.shape(1);
  FArr k = AsArray<FArr>(keys, "keys", {-1}, "N");
  if (P < 1) Fail("max_pixels", "expected >= 1, got " + std::to_string(P));
  if (field.ndim() != 5 || field.shape(0) != B || field.shape(2) != 2 || field.shape(3) * field.shape(4) != HW)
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

FArr ConePlanes(py::handle uv, py::handle direction, py::handle usable, py::handle count, float tan_half) {
  Pixels px = AsPixels(uv, direction, usable, count);
  FArr planes({px.B * px.K, 3, 2 * px.P});
  {
    py::gil_scoped_release release;
    mvpnp::voting::ConePlanes(px.uv.data(), px.direction.data(), px.usable.data(), px.B, px.K, px.P, tan_half,
                              planes.mutable_data());
  }
  return planes;
}

py::tuple DrawHypotheses(py::handle uv, py::handle direction, py::handle usable, py::handle count, py::handle r,
                         float parallel_sin, float far_px) {
  Pixels px = AsPixels(uv, direction, usable, count);
  FArr rr = AsArray<FArr>(r, "r", {px.B * px.K, -1, 2}, "QN2");
  const int N = static_cast<int>(rr.shape(1));
  for (int b = 0; b < px.B; ++b)
    if (px.count.data()[b] > px.P) Fail("count", "more pixels than uv holds");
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
  *Q = static_cast<int>(a.shape(0));
  *P = static_cast<int>(a.shape(2) / 2);
  return a;
}

IArr CountInliers(py::handle planes, py::handle points, int threads) {
  int Q, P;
  FArr pl = Planes(planes, &Q, &P);
  FArr pt = AsArray<FArr>(points, "points", {Q, 2, -1}, "Q2N");
  const int N = static_cast<int>(pt.shape(2));
  IArr counts({Q, N});
  {
    py::gil_scoped_release release;
    mvpnp::voting::CountInliers(pl.data(), pt.data(), Q, P, N, counts.mutable_data(), threads);
  }
  return counts;
}

DArr RefineKeypoints(py::handle uv, py::handle direction, py::handle planes, py::handle x, int iterations,
                     int threads) {
  int Q, P;
  FArr pl = Planes(planes, &Q, &P);
  FArr u = AsArray<FArr>(uv, "uv", {-1, 2, P}, "B2P");
  const int B = static_cast<int>(u.shape(0));
  if (B == 0 || Q % B != 0) Fail("planes", "expected B * K = " + std::to_string(Q) + " problems for B = " + std::to_string(B));
  const int K = Q / B;
  FArr d = AsArray<FArr>(direction, "direction", {B, K, 2, P}, "BK2P");
  DArr x0 = AsArray<DArr>(x, "x", {Q, 2}, "Q2");
  if (iterations < 0) Fail("iterations", "expected >= 0, got " + std::to_string(iterations));
  DArr out({Q, 2});
  std::copy(x0.data(), x0.data() + 2 * Q, out.mutable_data());
  {
    py::gil_scoped_release release;
    mvpnp::voting::RefineKeypoints(u.data(), d.data(), pl.data(), B, K, P, iterations, out.mutable_data(), threads);
  }
  return out;
}

py::tuple HypothesisDistribution(py::handle points, py::handle weights, int topk) {
  FArr pt = AsArray<FArr>(points, "points", {-1, 2, -1}, "Q2N");
  const int Q = static_cast<int>(pt.shape(0)), N = static_cast<int>(pt.shape(2));
  py::array_t<int32_t, py::array::c_style | py::array::forcecast> w =
      AsArray<py::array_t<int32_t, py::array::c_style | py::array::forcecast>>(weights, "weights", {Q, N}, "QN");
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

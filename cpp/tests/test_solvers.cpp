// Tests of the minimal solvers below the Python binding: the quartic, P3P, the 4-point PnP, EPnP
// and Kabsch, against known roots and ground-truth poses. No test framework: each CHECK counts,
// and the last line reads "N passed, M failed"; the exit status is 0 only when nothing failed.
#include <Eigen/Dense>
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <vector>

#include "minimal/epnp.h"
#include "minimal/kabsch.h"
#include "minimal/minimal.h"
#include "minimal/p3p.h"

using Eigen::Matrix3d;
using Eigen::Vector2d;
using Eigen::Vector3d;

namespace {

int g_passed = 0, g_failed = 0;

void Check(bool ok, const char* what, int line) {
  if (ok) {
    ++g_passed;
  } else {
    ++g_failed;
    std::printf("FAILED line %d: %s\n", line, what);
  }
}
#define CHECK(cond) Check((cond), #cond, __LINE__)

std::mt19937_64 g_rng(12345);

double Uniform(double lo, double hi) { return std::uniform_real_distribution<double>(lo, hi)(g_rng); }

Matrix3d RandomRotation() {
  Eigen::Quaterniond q(std::normal_distribution<double>()(g_rng), std::normal_distribution<double>()(g_rng),
                       std::normal_distribution<double>()(g_rng), std::normal_distribution<double>()(g_rng));
  return q.normalized().toRotationMatrix();
}

double RotErrDeg(const Matrix3d& A, const Matrix3d& B) {
  const double s = (A - B).norm() / (2.0 * std::sqrt(2.0));  // = sin(angle / 2)
  return 2.0 * std::asin(std::min(1.0, s)) * 180.0 / M_PI;
}

const Matrix3d kK = (Matrix3d() << 675.6, 0.0, 640.0, 0.0, 675.6, 360.0, 0.0, 0.0, 1.0).finished();

// n model points (planar: z = 0) and a pose that puts them 0.45-1 m in front of the camera.
void RandomScene(int n, bool planar, std::vector<double>* X, std::vector<double>* uv, Matrix3d* R, Vector3d* t) {
  *R = RandomRotation();
  *t = Vector3d(Uniform(-0.1, 0.1), Uniform(-0.08, 0.08), Uniform(0.45, 1.0));
  X->resize(3 * n);
  uv->resize(2 * n);
  for (int i = 0; i < n; ++i) {
    const Vector3d p(Uniform(-0.08, 0.08), Uniform(-0.08, 0.08), planar ? 0.0 : Uniform(-0.08, 0.08));
    const Vector3d h = kK * (*R * p + *t);
    for (int c = 0; c < 3; ++c) (*X)[3 * i + c] = p(c);
    (*uv)[2 * i] = h(0) / h(2);
    (*uv)[2 * i + 1] = h(1) / h(2);
  }
}

// Coefficients a[0] x^4 + ... + a[4] of lead * prod (x - r_k).
void FromRoots(double lead, const double r[4], double a[5]) {
  double c[5] = {lead, 0, 0, 0, 0};  // c[k]: coefficient of x^(4-k) while multiplying out
  int deg = 0;
  for (int k = 0; k < 4; ++k) {
    for (int j = deg + 1; j > 0; --j) c[j] -= r[k] * c[j - 1];
    ++deg;
  }
  std::copy(c, c + 5, a);
}

// Every true root has a distinct found root within tol, and there are no others.
bool RootsMatch(const double* found, int nf, const double* want, int nw, double tol) {
  if (nf != nw) return false;
  std::vector<double> f(found, found + nf), w(want, want + nw);
  std::sort(f.begin(), f.end());
  std::sort(w.begin(), w.end());
  for (int i = 0; i < nf; ++i)
    if (!(std::abs(f[i] - w[i]) <= tol * (1.0 + std::abs(w[i])))) return false;
  return true;
}

void TestQuartic() {
  double a[5], x[4];
  {  // four distinct roots, several leading coefficients and signs
    const double r[4] = {1.0, 2.0, 3.0, 4.0};
    for (double lead : {1.0, -2.5, 1e-3, 1e4}) {
      FromRoots(lead, r, a);
      CHECK(RootsMatch(x, mvpnp::detail::QuarticRoots(a, x), r, 4, 1e-9));
    }
  }
  {  // biquadratic (no odd terms after depression): +-1, +-2
    const double r[4] = {-2.0, -1.0, 1.0, 2.0};
    FromRoots(1.0, r, a);
    CHECK(RootsMatch(x, mvpnp::detail::QuarticRoots(a, x), r, 4, 1e-9));
  }
  {  // a complex pair: (x^2 + 1)(x - 1)(x - 2) has two real roots
    const double c[5] = {1.0, -3.0, 3.0, -3.0, 2.0};
    const double r[2] = {1.0, 2.0};
    CHECK(RootsMatch(x, mvpnp::detail::QuarticRoots(c, x), r, 2, 1e-9));
  }
  {  // a double root: found twice, to about sqrt(eps) (Newton converges linearly there)
    const double r[4] = {1.0, 1.0, 2.0, 3.0};
    FromRoots(1.0, r, a);
    CHECK(RootsMatch(x, mvpnp::detail::QuarticRoots(a, x), r, 4, 1e-6));
  }
  {  // two roots 1e-7 apart
    const double r[4] = {-2.0, 1.0, 1.0 + 1e-7, 5.0};
    FromRoots(1.0, r, a);
    CHECK(RootsMatch(x, mvpnp::detail::QuarticRoots(a, x), r, 4, 1e-6));
  }
  {  // a quadruple root, x = 2: all found near it, the polynomial ~0 there
    const double r[4] = {2.0, 2.0, 2.0, 2.0};
    FromRoots(1.0, r, a);
    const int k = mvpnp::detail::QuarticRoots(a, x);
    CHECK(k >= 1);
    for (int i = 0; i < k; ++i) CHECK(std::abs(x[i] - 2.0) < 1e-3);
  }
  {  // random real roots: agree with the roots they came from
    for (int trial = 0; trial < 200; ++trial) {
      double r[4];
      for (double& v : r) v = Uniform(-10.0, 10.0);
      std::sort(r, r + 4);
      if (r[1] - r[0] < 1e-3 || r[2] - r[1] < 1e-3 || r[3] - r[2] < 1e-3) continue;
      FromRoots(Uniform(0.1, 10.0), r, a);
      CHECK(RootsMatch(x, mvpnp::detail::QuarticRoots(a, x), r, 4, 1e-7));
    }
  }
  {  // a vanishing leading coefficient is not a quartic: no roots rather than garbage
    const double c[5] = {0.0, 1.0, -3.0, 2.0, 0.5};
    CHECK(mvpnp::detail::QuarticRoots(c, x) == 0);
  }
}

void TestP3P() {
  int found = 0, exact = 0, trials = 300;
  for (int trial = 0; trial < trials; ++trial) {
    std::vector<double> X, uv;
    Matrix3d R;
    Vector3d t;
    RandomScene(3, false, &X, &uv, &R, &t);
    Vector3d P[3], f[3];
    for (int k = 0; k < 3; ++k) {
      P[k] = Vector3d(X[3 * k], X[3 * k + 1], X[3 * k + 2]);
      f[k] = (R * P[k] + t).normalized();
    }
    Matrix3d Rs[4];
    Vector3d ts[4];
    const int n = mvpnp::detail::P3P(P, f, Rs, ts);
    double best_deg = 1e9, best_m = 1e9;
    for (int c = 0; c < n; ++c) {
      CHECK((Rs[c].transpose() * Rs[c] - Matrix3d::Identity()).norm() < 1e-9 && Rs[c].determinant() > 0.0);
      if (RotErrDeg(Rs[c], R) < best_deg) {
        best_deg = RotErrDeg(Rs[c], R);
        best_m = (ts[c] - t).norm();
      }
    }
    found += best_deg < 1e-4 && best_m < 1e-6;
    exact += best_deg < 1e-6 && best_m < 1e-8;
  }
  // Where two real roots nearly coincide the polished root is good to about sqrt(eps) only, so a
  // few scenes get the true pose to 1e-4 deg rather than to 1e-6.
  std::printf("P3P: true pose among the candidates in %d of %d scenes (to 1e-6 deg in %d)\n", found, trials, exact);
  CHECK(found == trials);
  CHECK(exact >= trials * 95 / 100);
  {  // coincident points: no candidates
    Vector3d P[3] = {Vector3d(0, 0, 0), Vector3d(0, 0, 0), Vector3d(0.1, 0, 0)};
    Vector3d f[3] = {Vector3d(0, 0, 1), Vector3d(0, 0, 1), Vector3d(0.1, 0, 1).normalized()};
    Matrix3d Rs[4];
    Vector3d ts[4];
    CHECK(mvpnp::detail::P3P(P, f, Rs, ts) == 0);
  }
}

void TestP3P4() {
  int exact = 0, trials = 300;
  for (int trial = 0; trial < trials; ++trial) {
    std::vector<double> X, uv;
    Matrix3d R, Re;
    Vector3d t, te;
    RandomScene(4, false, &X, &uv, &R, &t);
    if (mvpnp::P3P4(X.data(), uv.data(), kK, &Re, &te)) exact += RotErrDeg(Re, R) < 1e-6 && (te - t).norm() < 1e-8;
  }
  std::printf("P3P4: exact in %d of %d scenes\n", exact, trials);
  CHECK(exact >= trials - 1);
}

void TestEpnp() {
  for (bool planar : {false, true}) {
    for (int n : {5, 6, 9, 20, 100}) {
      for (int trial = 0; trial < 20; ++trial) {
        std::vector<double> X, uv;
        Matrix3d R, Re;
        Vector3d t, te;
        RandomScene(n, planar, &X, &uv, &R, &t);
        const bool ok = mvpnp::Epnp(X.data(), uv.data(), n, kK, &Re, &te);
        CHECK(ok);
        if (!ok) continue;
        CHECK(RotErrDeg(Re, R) < 1e-6);
        CHECK((te - t).norm() < 1e-8);
        CHECK(std::abs(Re.determinant() - 1.0) < 1e-12);
      }
    }
  }
  {  // collinear points do not determine the pose: a failure, or at least no NaN
    std::vector<double> X, uv;
    Matrix3d R, Re;
    Vector3d t, te;
    RandomScene(6, false, &X, &uv, &R, &t);
    for (int i = 0; i < 6; ++i) {
      const Vector3d p(0.01 * i, 0.02 * i, -0.01 * i);
      const Vector3d h = kK * (R * p + t);
      for (int c = 0; c < 3; ++c) X[3 * i + c] = p(c);
      uv[2 * i] = h(0) / h(2);
      uv[2 * i + 1] = h(1) / h(2);
    }
    if (mvpnp::Epnp(X.data(), uv.data(), 6, kK, &Re, &te)) CHECK(Re.allFinite() && te.allFinite());
  }
}

void TestKabsch() {
  for (int trial = 0; trial < 50; ++trial) {
    const Matrix3d R = RandomRotation();
    const Vector3d t(Uniform(-1, 1), Uniform(-1, 1), Uniform(-1, 1));
    std::vector<Vector3d> src, dst;
    for (int i = 0; i < 5; ++i) {
      src.emplace_back(Uniform(-1, 1), Uniform(-1, 1), Uniform(-1, 1));
      dst.push_back(R * src.back() + t);
    }
    Matrix3d Re;
    Vector3d te;
    mvpnp::detail::Kabsch(src, dst, &Re, &te);
    CHECK(RotErrDeg(Re, R) < 1e-9 && (te - t).norm() < 1e-12);
  }
  {  // a mirrored target: the best proper rotation, never a reflection
    std::vector<Vector3d> src = {Vector3d(1, 0, 0), Vector3d(0, 1, 0), Vector3d(0, 0, 1), Vector3d(1, 1, 1)};
    std::vector<Vector3d> dst;
    for (const auto& p : src) dst.emplace_back(-p(0), p(1), p(2));
    Matrix3d Re;
    Vector3d te;
    mvpnp::detail::Kabsch(src, dst, &Re, &te);
    CHECK(std::abs(Re.determinant() - 1.0) < 1e-12);
  }
}

}  // namespace

int main() {
  TestQuartic();
  TestP3P();
  TestP3P4();
  TestEpnp();
  TestKabsch();
  std::printf("%d passed, %d failed\n", g_passed, g_failed);
  return g_failed == 0 ? 0 : 1;
}

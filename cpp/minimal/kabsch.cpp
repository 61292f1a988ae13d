#include "minimal/kabsch.h"

#include <Eigen/Dense>

namespace mvpnp {
namespace detail {

using Eigen::Matrix3d;
using Eigen::Vector3d;

void Kabsch(const std::vector<Vector3d>& src, const std::vector<Vector3d>& dst, Matrix3d* R,
            Vector3d* t) {
  const int n = static_cast<int>(src.size());
  Vector3d ms = Vector3d::Zero(), md = Vector3d::Zero();
  for (int i = 0; i < n; ++i) {
    ms += src[i];
    md += dst[i];
  }
  ms /= n;
  md /= n;
  Matrix3d H = Matrix3d::Zero();
  for (int i = 0; i < n; ++i) H += (dst[i] - md) * (src[i] - ms).transpose();
  Eigen::JacobiSVD<Matrix3d> svd(H, Eigen::ComputeFullU | Eigen::ComputeFullV);
  Matrix3d D = Matrix3d::Identity();
  D(2, 2) = (svd.matrixU() * svd.matrixV().transpose()).determinant() < 0 ? -1.0 : 1.0;
  *R = svd.matrixU() * D * svd.matrixV().transpose();
  *t = md - *R * ms;
}


}  // namespace detail
}  // namespace mvpnp

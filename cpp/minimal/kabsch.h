// Rigid alignment of two point sets (Kabsch / Umeyama without scale).
#pragma once

#include <Eigen/Core>

#include <vector>

namespace mvpnp {
namespace detail {

// Rigid (R, t) minimising sum |R src_i + t - dst_i|^2 (a proper rotation, det R = +1).
void Kabsch(const std::vector<Eigen::Vector3d>& src, const std::vector<Eigen::Vector3d>& dst, Eigen::Matrix3d* R,
            Eigen::Vector3d* t);

}  // namespace detail
}  // namespace mvpnp

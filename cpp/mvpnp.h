// Multi-view PnP on Ceres (placeholder header; the solver is built here).
#pragma once
namespace mvpnp {
int version();
}

cmake_minimum_required(VERSION 3.18)
project(mvpvnet_pnp LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(MVPNP_BUILD_PYTHON "Build the Python extension _mvpnp" ON)
option(MVPNP_BUILD_TESTS "Build the C++ tests of the solver library (cpp/tests)" OFF)

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(Ceres REQUIRED)

# Minimal solvers on Eigen alone: Kabsch, EPnP, P3P.
add_library(mvpnp_minimal STATIC cpp/kabsch.cpp cpp/epnp.cpp cpp/p3p.cpp)
target_include_directories(mvpnp_minimal PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/cpp)
target_link_libraries(mvpnp_minimal PUBLIC Eigen3::Eigen)
target_compile_options(mvpnp_minimal PRIVATE -O3)

# The solver library: Ceres + Eigen, no Python.
add_library(mvpnp STATIC cpp/validate.cpp cpp/init.cpp cpp/solver.cpp cpp/batch.cpp)
target_link_libraries(mvpnp PUBLIC mvpnp_minimal Ceres::ceres Eigen3::Eigen)
target_compile_options(mvpnp PRIVATE -O3)

# The voting kernels: plain C++ loops (one build per SIMD level, chosen at run time).
add_library(mvpnp_voting STATIC cpp/voting.cpp)
target_include_directories(mvpnp_voting PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/cpp)
# no FMA contraction: the stages round like PyTorch's elementwise float32 operations
# -fopenmp-simd: the `omp simd` reductions only, no OpenMP runtime
target_compile_options(mvpnp_voting PRIVATE -O3 -ffp-contract=off -fopenmp-simd)
find_package(Threads REQUIRED)
target_link_libraries(mvpnp_voting PUBLIC Threads::Threads)

if(MVPNP_BUILD_PYTHON)
  find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
  find_package(pybind11 CONFIG REQUIRED)
  pybind11_add_module(_mvpnp cpp/bindings.cpp cpp/voting_bindings.cpp)
  target_link_libraries(_mvpnp PRIVATE mvpnp mvpnp_voting)
  install(TARGETS _mvpnp LIBRARY DESTINATION mvpvnet)
endif()

if(MVPNP_BUILD_TESTS)
  add_executable(test_solvers cpp/tests/test_solvers.cpp)
  target_link_libraries(test_solvers PRIVATE mvpnp_minimal)
  target_compile_options(test_solvers PRIVATE -O2)
endif()

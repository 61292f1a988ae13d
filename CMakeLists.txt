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

# One folder of cpp/ per library; every #include is a path relative to cpp/ ("pnp/mvpnp.h").
set(MVPNP_INCLUDE_DIR ${CMAKE_CURRENT_SOURCE_DIR}/cpp)

# cpp/minimal: minimal solvers on Eigen alone: Kabsch, EPnP, P3P (public header minimal/minimal.h).
add_library(mvpnp_minimal STATIC cpp/minimal/kabsch.cpp cpp/minimal/epnp.cpp cpp/minimal/p3p.cpp)
target_include_directories(mvpnp_minimal PUBLIC ${MVPNP_INCLUDE_DIR})
target_link_libraries(mvpnp_minimal PUBLIC Eigen3::Eigen)
target_compile_options(mvpnp_minimal PRIVATE -O3)

# cpp/pnp: the solver library, Ceres + Eigen, no Python (public header pnp/mvpnp.h).
add_library(mvpnp STATIC cpp/pnp/validate.cpp cpp/pnp/init.cpp cpp/pnp/solver.cpp cpp/pnp/batch.cpp)
target_link_libraries(mvpnp PUBLIC mvpnp_minimal Ceres::ceres Eigen3::Eigen)
target_compile_options(mvpnp PRIVATE -O3)

# cpp/voting: the voting kernels, plain C++ loops (one build per SIMD level, chosen at run time).
add_library(mvpnp_voting STATIC cpp/voting/voting.cpp)
target_include_directories(mvpnp_voting PUBLIC ${MVPNP_INCLUDE_DIR})
# no FMA contraction: the stages round like PyTorch's elementwise float32 operations
# -fopenmp-simd: the `omp simd` reductions only, no OpenMP runtime
target_compile_options(mvpnp_voting PRIVATE -O3 -ffp-contract=off -fopenmp-simd)
find_package(Threads REQUIRED)
target_link_libraries(mvpnp_voting PUBLIC Threads::Threads)

if(MVPNP_BUILD_PYTHON)
  find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
  find_package(pybind11 CONFIG REQUIRED)
  # cpp/python: the extension module, binding both libraries.
  pybind11_add_module(_mvpnp cpp/python/bindings.cpp cpp/python/voting_bindings.cpp)
  target_link_libraries(_mvpnp PRIVATE mvpnp mvpnp_voting)
  install(TARGETS _mvpnp LIBRARY DESTINATION mvpvnet)
endif()

if(MVPNP_BUILD_TESTS)
  add_executable(test_solvers cpp/tests/test_solvers.cpp)
  target_link_libraries(test_solvers PRIVATE mvpnp_minimal)
  target_compile_options(test_solvers PRIVATE -O2)
endif()

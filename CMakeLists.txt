cmake_minimum_required(VERSION 3.18)
project(mvpvnet_pnp LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Eigen3 3.3 REQUIRED NO_MODULE)
find_package(Ceres REQUIRED)
find_package(Python 3.9 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(pybind11 CONFIG REQUIRED)

# The solver library: Ceres + Eigen, no Python.
add_library(mvpnp STATIC cpp/mvpnp.cpp)
target_include_directories(mvpnp PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/cpp)
target_link_libraries(mvpnp PUBLIC Ceres::ceres Eigen3::Eigen)
target_compile_options(mvpnp PRIVATE -O3)

# The Python binding.
pybind11_add_module(_mvpnp cpp/bindings.cpp)
target_link_libraries(_mvpnp PRIVATE mvpnp)
install(TARGETS _mvpnp LIBRARY DESTINATION mvpvnet)

cmake_minimum_required(VERSION 3.16)
project(jaxba_bench_peers CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

# Debian: apt-get install libceres-dev cmake g++
find_package(Ceres REQUIRED)

add_executable(ceres_bal ceres_bal.cc)
target_link_libraries(ceres_bal PRIVATE Ceres::ceres)

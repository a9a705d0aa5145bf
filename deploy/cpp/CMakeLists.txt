# leader_policy: fly the exported leader.ts from C++ (no Python on the target).
#
#   cmake -S deploy/cpp -B /tmp/leader-build -DCMAKE_BUILD_TYPE=Release \
#         -DCMAKE_PREFIX_PATH="$(.venv/bin/python -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build /tmp/leader-build -j2
#
# Builds against the libtorch inside the installed torch wheel; keep the build folder
# outside the source tree (or in deploy/cpp/build/, which git ignores).
cmake_minimum_required(VERSION 3.18)
project(uavbridge_leader_policy LANGUAGES CXX)

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Torch REQUIRED)

add_executable(leader_policy main.cpp)
target_link_libraries(leader_policy PRIVATE "${TORCH_LIBRARIES}")
target_compile_features(leader_policy PRIVATE cxx_std_20)
target_compile_options(leader_policy PRIVATE -Wall -Wextra)
# find libtorch where it was found at build time, without LD_LIBRARY_PATH
get_filename_component(_torch_lib_dir "${TORCH_LIBRARY}" DIRECTORY)
set_target_properties(leader_policy PROPERTIES BUILD_RPATH "${_torch_lib_dir}" INSTALL_RPATH "${_torch_lib_dir}")

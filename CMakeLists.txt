# CMake build of the nbf ops, from the same source and flag lists as setup.py (csrc/build.json).
#
#   cmake -S . -B build/cmake -DCMAKE_BUILD_TYPE=Release [-DNBF_WITH_CUDA=ON]
#   cmake --build build/cmake -j2 && ctest --test-dir build/cmake --output-on-failure
#
# Targets: nbf_ops, a shared library that registers torch.ops.nbf.* when loaded
# (torch.ops.load_library, or NBF_EXT_LIBRARY=<path> before `import nbf_ext`), and
# test_render_math, a torch-free C++ test of csrc/render/render_math.h run by ctest.
cmake_minimum_required(VERSION 3.19)
project(nbf LANGUAGES CXX)
option(NBF_WITH_CUDA "Build the CUDA kernels too" OFF)
if(NBF_WITH_CUDA)
  enable_language(CUDA)
endif()

file(READ "${CMAKE_CURRENT_SOURCE_DIR}/csrc/build.json" NBF_JSON)
function(nbf_json_list out key)
  string(JSON n LENGTH "${NBF_JSON}" ${key})
  set(items "")
  if(n GREATER 0)
    math(EXPR last "${n} - 1")
    foreach(i RANGE ${last})
      string(JSON item GET "${NBF_JSON}" ${key} ${i})
      list(APPEND items "${item}")
    endforeach()
  endif()
  set(${out} "${items}" PARENT_SCOPE)
endfunction()
nbf_json_list(NBF_CPU_SOURCES cpu_sources)
nbf_json_list(NBF_CUDA_SOURCES cuda_sources)
nbf_json_list(NBF_CXX_FLAGS cxx_flags)
nbf_json_list(NBF_NVCC_FLAGS nvcc_flags)
nbf_json_list(NBF_LINK_FLAGS link_flags)
nbf_json_list(NBF_TEST_SOURCES test_sources)
string(JSON NBF_CUDA_DEFINE GET "${NBF_JSON}" cuda_define)
list(TRANSFORM NBF_CPU_SOURCES PREPEND "${CMAKE_CURRENT_SOURCE_DIR}/")
list(TRANSFORM NBF_CUDA_SOURCES PREPEND "${CMAKE_CURRENT_SOURCE_DIR}/")
list(TRANSFORM NBF_TEST_SOURCES PREPEND "${CMAKE_CURRENT_SOURCE_DIR}/")

# The torch and Eigen of the Python environment that will load the library.
find_package(Python3 REQUIRED COMPONENTS Interpreter)
execute_process(COMMAND ${Python3_EXECUTABLE} -c "import torch; print(torch.utils.cmake_prefix_path)"
                OUTPUT_VARIABLE NBF_TORCH_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
list(APPEND CMAKE_PREFIX_PATH "${NBF_TORCH_PREFIX}")
find_package(Torch REQUIRED)
execute_process(COMMAND ${Python3_EXECUTABLE} -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"
                OUTPUT_VARIABLE NBF_SITE OUTPUT_STRIP_TRAILING_WHITESPACE)
find_path(NBF_EIGEN_DIR Eigen/Core HINTS "$ENV{EIGEN_INCLUDE_DIR}" "${NBF_SITE}/cmeel.prefix/include/eigen3"
          /usr/include/eigen3 /usr/local/include/eigen3 REQUIRED)

set(sources ${NBF_CPU_SOURCES})
if(NBF_WITH_CUDA)
  list(APPEND sources ${NBF_CUDA_SOURCES})
endif()
add_library(nbf_ops SHARED ${sources})
target_include_directories(nbf_ops PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/csrc" "${NBF_EIGEN_DIR}")
target_link_libraries(nbf_ops PRIVATE ${TORCH_LIBRARIES})
target_link_options(nbf_ops PRIVATE ${NBF_LINK_FLAGS})
target_compile_options(nbf_ops PRIVATE $<$<COMPILE_LANGUAGE:CXX>:${NBF_CXX_FLAGS}>)
set_target_properties(nbf_ops PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
if(NBF_WITH_CUDA)
  target_compile_definitions(nbf_ops PRIVATE ${NBF_CUDA_DEFINE})
  target_compile_options(nbf_ops PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:${NBF_NVCC_FLAGS}>)
endif()

enable_testing()
add_executable(test_render_math ${NBF_TEST_SOURCES})
target_include_directories(test_render_math PRIVATE "${CMAKE_CURRENT_SOURCE_DIR}/csrc")
target_compile_options(test_render_math PRIVATE ${NBF_CXX_FLAGS})
set_target_properties(test_render_math PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
add_test(NAME render_math COMMAND test_render_math)

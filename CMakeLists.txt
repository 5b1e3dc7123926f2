cmake_minimum_required(VERSION 3.18)
if(DEFINED SKBUILD_PROJECT_NAME)
  project(${SKBUILD_PROJECT_NAME} VERSION ${SKBUILD_PROJECT_VERSION} LANGUAGES CXX)
else()
  # one version source: __version__ in oaaformer/__init__.py (numeric part only for CMake)
  file(STRINGS "${CMAKE_CURRENT_SOURCE_DIR}/oaaformer/__init__.py" _oaaformer_version_line
       REGEX "^__version__ = ")
  string(REGEX MATCH "[0-9]+(\\.[0-9]+)*" _oaaformer_version "${_oaaformer_version_line}")
  project(oaaformer VERSION ${_oaaformer_version} LANGUAGES CXX)
endif()

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(OAAFORMER_BUILD_TESTS "Build the C++ unit tests (ctest)" OFF)
if(DEFINED SKBUILD)
  set(_oaa_python_default ON)
else()
  set(_oaa_python_default OFF)
endif()
option(OAAFORMER_BUILD_PYTHON "Build the pybind11 module" ${_oaa_python_default})
option(OAAFORMER_SANITIZE "Build with -fsanitize=address,undefined" OFF)
option(OAAFORMER_OPENMP "Use OpenMP for multi-threading" ON)

if(OAAFORMER_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer -fno-sanitize-recover=all)
  add_link_options(-fsanitize=address,undefined)
endif()

# Eigen: the PyPI package cmeel-eigen (a build requirement) installs Eigen3Config.cmake under
# <site-packages>/cmeel.prefix; add that prefix, then fall back to a system Eigen.
find_package(Python 3.8 COMPONENTS Interpreter QUIET)
if(Python_Interpreter_FOUND)
  execute_process(
    COMMAND "${Python_EXECUTABLE}" -c "import cmeel, pathlib; print(pathlib.Path(cmeel.__file__).resolve().parent.parent / 'cmeel.prefix')"
    OUTPUT_VARIABLE OAAFORMER_CMEEL_PREFIX OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET)
  if(OAAFORMER_CMEEL_PREFIX AND EXISTS "${OAAFORMER_CMEEL_PREFIX}")
    list(APPEND CMAKE_PREFIX_PATH "${OAAFORMER_CMEEL_PREFIX}")
  endif()
endif()
find_package(Eigen3 3.3 CONFIG QUIET)
if(NOT TARGET Eigen3::Eigen)
  message(FATAL_ERROR "oaaformer: Eigen3 not found. Install the PyPI package 'cmeel-eigen' "
                      "(pip install cmeel-eigen) or a system Eigen (>= 3.3), or pass -DEigen3_DIR=...")
endif()

if(OAAFORMER_OPENMP)
  find_package(OpenMP COMPONENTS CXX)
endif()

if(OAAFORMER_BUILD_TESTS)
  enable_testing()
endif()
add_subdirectory(csrc)

# cranio C++17 runtime: library (C++ API + C ABI), cranio-cli, gtest units, libFuzzer targets.
# ONNX Runtime 1.29.0 is found under ONNXRUNTIME_ROOT (include/ + lib/), as assembled by
# scripts/fetch_onnxruntime.sh (default: cpp_runtime/third_party/onnxruntime).
cmake_minimum_required(VERSION 3.16)
project(cranio VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(CRANIO_BUILD_CLI "Build cranio-cli (needs OpenCV core, imgproc and imgcodecs)" ON)
option(CRANIO_BUILD_TESTS "Build the gtest unit tests" ON)
option(CRANIO_BUILD_FUZZERS "Build libFuzzer targets (needs clang)" OFF)
option(CRANIO_SANITIZE "Build with AddressSanitizer + UndefinedBehaviorSanitizer" OFF)
option(CRANIO_BUILD_JNI "Build libcranio_jni, the Java binding's JNI shim (bindings/java; needs the CLI's decoder and jni.h)" ON)
set(ONNXRUNTIME_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/third_party/onnxruntime" CACHE PATH
    "ONNX Runtime 1.29.0 with include/onnxruntime_cxx_api.h and lib/libonnxruntime.so")

include(GNUInstallDirs)

# --- ONNX Runtime --------------------------------------------------------------------------------
find_path(ORT_INCLUDE_DIR onnxruntime_cxx_api.h PATHS "${ONNXRUNTIME_ROOT}/include" NO_DEFAULT_PATH)
find_library(ORT_LIBRARY NAMES onnxruntime PATHS "${ONNXRUNTIME_ROOT}/lib" NO_DEFAULT_PATH)
if(NOT ORT_INCLUDE_DIR OR NOT ORT_LIBRARY)
  message(FATAL_ERROR "ONNX Runtime not found under ONNXRUNTIME_ROOT=${ONNXRUNTIME_ROOT}; "
                      "run scripts/fetch_onnxruntime.sh or pass -DONNXRUNTIME_ROOT=<dir with include/ and lib/>")
endif()
file(STRINGS "${ORT_INCLUDE_DIR}/onnxruntime_c_api.h" _ort_api REGEX "^#define ORT_API_VERSION [0-9]+")
string(REGEX REPLACE ".* ([0-9]+)$" "\\1" ORT_API_VERSION "${_ort_api}")
if(NOT ORT_API_VERSION EQUAL 29)
  message(FATAL_ERROR "ONNX Runtime headers have ORT_API_VERSION=${ORT_API_VERSION}; cranio pins 1.29 (API 29)")
endif()
add_library(onnxruntime::onnxruntime SHARED IMPORTED)
set_target_properties(onnxruntime::onnxruntime PROPERTIES
  IMPORTED_LOCATION "${ORT_LIBRARY}"
  IMPORTED_SONAME "libonnxruntime.so.1"
  INTERFACE_INCLUDE_DIRECTORIES "${ORT_INCLUDE_DIR}")

find_package(nlohmann_json 3.2 REQUIRED)
find_package(ZLIB REQUIRED)  # zipped bundles (the Android NDK and iOS SDK ship zlib)
# Scan fit: header-only Eigen (linear algebra) and nanoflann (exact k-d tree k-NN); nothing to link.
find_package(Eigen3 3.3 REQUIRED NO_MODULE)  # Debian: libeigen3-dev
find_path(NANOFLANN_INCLUDE_DIR nanoflann.hpp)  # Debian: libnanoflann-dev
if(NOT NANOFLANN_INCLUDE_DIR)
  message(FATAL_ERROR "nanoflann.hpp not found (Debian: libnanoflann-dev; scripts/install_cpp_deps.sh)")
endif()
# SHA-256 for bundle checks: OpenSSL's libcrypto where available (fast), else the embedded one (mobile).
option(CRANIO_USE_OPENSSL "Use OpenSSL's SHA-256 when found" ON)
if(CRANIO_USE_OPENSSL)
  find_package(OpenSSL COMPONENTS Crypto)
endif()

# Deterministic float code: no FMA contraction (GCC contracts by default on ARM64), so the few float
# operations done outside ONNX graphs (STL normals) match numpy bit for bit.
set(CRANIO_FLAGS -Wall -Wextra -ffp-contract=off)
if(CRANIO_SANITIZE)
  # -g1: line tables are all a sanitizer report needs; full debug info doubled the build's compile time
  list(APPEND CRANIO_FLAGS -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g1)
  add_link_options(-fsanitize=address,undefined)
endif()

# --- library -------------------------------------------------------------------------------------
set(CRANIO_SOURCES
  src/bundle.cc src/sha256.cc src/image.cc src/model.cc src/detector.cc src/landmarker.cc
  src/face_fit.cc src/skull.cc src/predictor.cc src/mesh_io.cc src/c_api.cc src/zip_source.cc
  src/scan_fit.cc src/scan_input.cc src/onnx_external.cc src/person.cc src/session_cache.cc src/joint_fit.cc)
# Compiled once, linked into the shared library (the product) and a static twin for tests/fuzzers
# that reach internal headers (bundle loader, SHA-256).
add_library(cranio_objects OBJECT ${CRANIO_SOURCES})
set_target_properties(cranio_objects PROPERTIES POSITION_INDEPENDENT_CODE ON)
target_include_directories(cranio_objects PUBLIC include PRIVATE src)
target_include_directories(cranio_objects SYSTEM PUBLIC ${NANOFLANN_INCLUDE_DIR})
target_link_libraries(cranio_objects PUBLIC onnxruntime::onnxruntime nlohmann_json::nlohmann_json ZLIB::ZLIB Eigen3::Eigen)
target_compile_options(cranio_objects PRIVATE ${CRANIO_FLAGS})
if(OPENSSL_FOUND)
  target_compile_definitions(cranio_objects PRIVATE CRANIO_HAVE_OPENSSL)
  target_link_libraries(cranio_objects PUBLIC OpenSSL::Crypto)
endif()
# The ORT C++ and nlohmann headers dominate compile time; parse them once.
target_precompile_headers(cranio_objects PRIVATE <onnxruntime_cxx_api.h> <nlohmann/json.hpp>)

add_library(cranio SHARED $<TARGET_OBJECTS:cranio_objects>)
add_library(cranio::cranio ALIAS cranio)
target_include_directories(cranio PUBLIC
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_link_libraries(cranio PRIVATE onnxruntime::onnxruntime ZLIB::ZLIB $<$<BOOL:${OPENSSL_FOUND}>:OpenSSL::Crypto>)
set_target_properties(cranio PROPERTIES VERSION ${PROJECT_VERSION} SOVERSION 0
  BUILD_RPATH "$<TARGET_FILE_DIR:cranio>;${ONNXRUNTIME_ROOT}/lib" INSTALL_RPATH "$ORIGIN")

add_library(cranio_internal STATIC $<TARGET_OBJECTS:cranio_objects>)
target_include_directories(cranio_internal PUBLIC include src)
target_include_directories(cranio_internal SYSTEM PUBLIC ${NANOFLANN_INCLUDE_DIR})
target_link_libraries(cranio_internal PUBLIC onnxruntime::onnxruntime nlohmann_json::nlohmann_json ZLIB::ZLIB Eigen3::Eigen
                      $<$<BOOL:${OPENSSL_FOUND}>:OpenSSL::Crypto>)

# --- tools library: what the CLI and tests need beyond the library's API ----------------------------
# The result documents (cranio.result JSON) of `cranio-cli predict`: not in libcranio (issue #18 item 6).
add_library(cranio_tools STATIC tools/result_json.cc)
target_include_directories(cranio_tools PUBLIC tools include PRIVATE src)  # src: header-only json_write.h
target_link_libraries(cranio_tools PUBLIC nlohmann_json::nlohmann_json)
target_compile_options(cranio_tools PRIVATE ${CRANIO_FLAGS})

# --- CLI -----------------------------------------------------------------------------------------
if(CRANIO_BUILD_CLI OR CRANIO_BUILD_FUZZERS)
  # Image decoding (cv::imdecode, as the Python runtime's cv2), --overlay drawing and PNG encoding use
  # OpenCV core + imgproc + imgcodecs. Linked into the CLI, the JNI shim and the tools only: libcranio
  # stays free of OpenCV. Debian: libopencv-imgcodecs-dev libopencv-imgproc-dev (no CMake package
  # without libopencv-dev, so the headers and libraries are found directly when OpenCVConfig.cmake is absent).
  find_package(OpenCV QUIET COMPONENTS core imgproc imgcodecs)
  if(OpenCV_FOUND)
    set(CRANIO_OPENCV_LIBS opencv_imgcodecs opencv_imgproc opencv_core)
    set(CRANIO_OPENCV_INCLUDE ${OpenCV_INCLUDE_DIRS})
  else()
    find_path(CRANIO_OPENCV_INCLUDE opencv2/imgcodecs.hpp PATH_SUFFIXES opencv4)
    find_library(CRANIO_OPENCV_CORE opencv_core)
    find_library(CRANIO_OPENCV_IMGPROC opencv_imgproc)
    find_library(CRANIO_OPENCV_IMGCODECS opencv_imgcodecs)
    if(NOT CRANIO_OPENCV_INCLUDE OR NOT CRANIO_OPENCV_CORE OR NOT CRANIO_OPENCV_IMGPROC OR NOT CRANIO_OPENCV_IMGCODECS)
      message(FATAL_ERROR "cranio-cli needs OpenCV core + imgproc + imgcodecs (Debian: libopencv-imgcodecs-dev "
                          "libopencv-imgproc-dev; scripts/install_cpp_deps.sh), or configure with -DCRANIO_BUILD_CLI=OFF")
    endif()
    set(CRANIO_OPENCV_LIBS ${CRANIO_OPENCV_IMGCODECS} ${CRANIO_OPENCV_IMGPROC} ${CRANIO_OPENCV_CORE})
  endif()
  add_library(cranio_image_io STATIC tools/image_io.cc tools/mesh_read.cc tools/input_file.cc)
  target_include_directories(cranio_image_io PUBLIC tools include)
  target_include_directories(cranio_image_io SYSTEM PUBLIC ${CRANIO_OPENCV_INCLUDE})
  target_link_libraries(cranio_image_io PUBLIC ${CRANIO_OPENCV_LIBS})
  target_compile_options(cranio_image_io PRIVATE ${CRANIO_FLAGS})
  set_target_properties(cranio_image_io PROPERTIES POSITION_INDEPENDENT_CODE ON)  # linked into libcranio_jni.so
endif()
if(CRANIO_BUILD_CLI)
  add_library(cranio_overlay STATIC tools/overlay.cc)
  target_include_directories(cranio_overlay PUBLIC tools include)
  target_include_directories(cranio_overlay SYSTEM PRIVATE ${CRANIO_OPENCV_INCLUDE})
  target_link_libraries(cranio_overlay PUBLIC ${CRANIO_OPENCV_LIBS})
  target_compile_options(cranio_overlay PRIVATE ${CRANIO_FLAGS})
  find_package(CLI11 CONFIG REQUIRED)  # argument parsing; Debian: libcli11-dev (header-only)
  add_executable(cranio-cli tools/cranio_cli.cc)
  # Defaults when neither --bundle nor $CRANIO_BUNDLE is given: the repo's embedded bundle and sample photo.
  get_filename_component(_repo "${CMAKE_CURRENT_SOURCE_DIR}/.." ABSOLUTE)
  set(CRANIO_DEFAULT_BUNDLE "${_repo}/sdk/cranio/models/default" CACHE PATH "cranio-cli's default bundle")
  set(CRANIO_SAMPLE_IMAGE "${_repo}/sdk/cranio/samples/astronaut_640x480.jpg" CACHE FILEPATH "cranio-cli bench's default photo")
  target_compile_definitions(cranio-cli PRIVATE CRANIO_DEFAULT_BUNDLE="${CRANIO_DEFAULT_BUNDLE}"
                                                CRANIO_SAMPLE_IMAGE="${CRANIO_SAMPLE_IMAGE}")
  target_link_libraries(cranio-cli PRIVATE cranio cranio_tools cranio_image_io cranio_overlay nlohmann_json::nlohmann_json
                                         CLI11::CLI11)
  target_compile_options(cranio-cli PRIVATE ${CRANIO_FLAGS})
  set_target_properties(cranio-cli PROPERTIES BUILD_RPATH "$<TARGET_FILE_DIR:cranio>;${ONNXRUNTIME_ROOT}/lib"
                                              INSTALL_RPATH "$ORIGIN/../${CMAKE_INSTALL_LIBDIR}")
endif()

# --- Java binding (JNI shim) ---------------------------------------------------------------------
# Not in sanitizer builds: an ASan library cannot be loaded into a JVM that was not started with ASan.
if(CRANIO_BUILD_JNI AND CRANIO_BUILD_CLI AND NOT CRANIO_SANITIZE)
  add_subdirectory("${CMAKE_CURRENT_SOURCE_DIR}/../bindings/java" "${CMAKE_CURRENT_BINARY_DIR}/java")
endif()

# --- tests ---------------------------------------------------------------------------------------
if(CRANIO_BUILD_TESTS)
  enable_testing()
  find_package(GTest REQUIRED)
  find_package(Python3 COMPONENTS Interpreter REQUIRED)
  add_executable(cranio_tests tests/test_sha256.cc tests/test_bundle.cc tests/test_image.cc tests/test_mesh.cc
                              tests/test_c_api.cc tests/test_predictor.cc tests/test_scan_fit.cc
                              tests/test_session_cache.cc tests/test_joint_fit.cc)
  target_link_libraries(cranio_tests PRIVATE cranio_internal cranio_tools GTest::gtest GTest::gtest_main)
  if(CRANIO_BUILD_CLI)
    target_sources(cranio_tests PRIVATE tests/test_image_io.cc tests/test_mesh_read.cc)
    target_link_libraries(cranio_tests PRIVATE cranio_image_io)
    target_compile_definitions(cranio_tests PRIVATE CRANIO_FUZZ_REGRESSIONS="${CMAKE_CURRENT_SOURCE_DIR}/fuzz/regressions")
  endif()
  target_compile_options(cranio_tests PRIVATE ${CRANIO_FLAGS})
  # Compile time is the test suite's largest cost on 2 cores: the test files parse gtest and nlohmann-json
  # once (a precompiled header) and, in release builds, are compiled at -O1 while the library under test
  # keeps -O3 (their compile CPU 120 -> 72 s, quiet machine; no float result depends on -O under -ffp-contract=off).
  target_precompile_headers(cranio_tests PRIVATE <gtest/gtest.h> <nlohmann/json.hpp> <filesystem> <random>)
  target_compile_options(cranio_tests PRIVATE $<$<CONFIG:Release>:-O1>)
  set_target_properties(cranio_tests PROPERTIES BUILD_RPATH "${ONNXRUNTIME_ROOT}/lib")
  # The fixture bundle: tiny real ONNX graphs with the contract's I/O, built by a Python script (onnx).
  set(CRANIO_FIXTURE_BUNDLE "${CMAKE_CURRENT_BINARY_DIR}/fixture_bundle")
  add_custom_command(OUTPUT "${CRANIO_FIXTURE_BUNDLE}/manifest.json"
    COMMAND Python3::Interpreter "${CMAKE_CURRENT_SOURCE_DIR}/tests/make_fixture_bundle.py" "${CRANIO_FIXTURE_BUNDLE}"
    DEPENDS tests/make_fixture_bundle.py COMMENT "Building the fixture bundle")
  add_custom_target(fixture_bundle ALL DEPENDS "${CRANIO_FIXTURE_BUNDLE}/manifest.json")
  add_test(NAME cranio_tests COMMAND cranio_tests)
  set(_test_env "CRANIO_FIXTURE_BUNDLE=${CRANIO_FIXTURE_BUNDLE}")
  if(CRANIO_SANITIZE)
    list(APPEND _test_env "ASAN_OPTIONS=detect_leaks=1:abort_on_error=1:strict_string_checks=1"
                          "UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1"
                          "LSAN_OPTIONS=suppressions=${CMAKE_CURRENT_SOURCE_DIR}/tests/lsan.supp")
  endif()
  set_tests_properties(cranio_tests PROPERTIES ENVIRONMENT "${_test_env}")
endif()

# --- fuzzers -------------------------------------------------------------------------------------
if(CRANIO_BUILD_FUZZERS)
  if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
    message(FATAL_ERROR "CRANIO_BUILD_FUZZERS needs clang (CXX=clang++)")
  endif()
  foreach(fz fuzz_bundle fuzz_image_decode fuzz_mesh_read)
    add_executable(${fz} fuzz/${fz}.cc)
    target_compile_options(${fz} PRIVATE -fsanitize=fuzzer,address,undefined -g1)
    target_link_options(${fz} PRIVATE -fsanitize=fuzzer,address,undefined)
    target_link_libraries(${fz} PRIVATE cranio_internal cranio_image_io)
    set_target_properties(${fz} PROPERTIES BUILD_RPATH "${ONNXRUNTIME_ROOT}/lib")
  endforeach()
  target_compile_options(cranio_objects PRIVATE -fsanitize=fuzzer-no-link,address,undefined)
  target_compile_options(cranio_image_io PRIVATE -fsanitize=fuzzer-no-link,address,undefined)
endif()

# --- install + package config ----------------------------------------------------------------------
include(CMakePackageConfigHelpers)
install(TARGETS cranio EXPORT cranioTargets
  LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR} ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR}
  RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(DIRECTORY include/cranio DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
# libcranio needs libonnxruntime.so.1 at run time; ship it beside (RUNPATH $ORIGIN).
get_filename_component(_ort_real "${ORT_LIBRARY}" REALPATH)
install(FILES "${_ort_real}" DESTINATION ${CMAKE_INSTALL_LIBDIR} RENAME libonnxruntime.so.1)
if(CRANIO_BUILD_CLI)
  install(TARGETS cranio-cli RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
endif()
install(EXPORT cranioTargets NAMESPACE cranio:: DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/cranio)
configure_package_config_file(cmake/cranioConfig.cmake.in "${CMAKE_CURRENT_BINARY_DIR}/cranioConfig.cmake"
  INSTALL_DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/cranio)
write_basic_package_version_file("${CMAKE_CURRENT_BINARY_DIR}/cranioConfigVersion.cmake"
  VERSION ${PROJECT_VERSION} COMPATIBILITY SameMinorVersion)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/cranioConfig.cmake" "${CMAKE_CURRENT_BINARY_DIR}/cranioConfigVersion.cmake"
  DESTINATION ${CMAKE_INSTALL_LIBDIR}/cmake/cranio)
# Relocatable: prefix is found from the .pc file's own location (cmake --install --prefix works).
file(RELATIVE_PATH CRANIO_PC_TO_PREFIX "/p/${CMAKE_INSTALL_LIBDIR}/pkgconfig" "/p")
configure_file(cmake/cranio.pc.in "${CMAKE_CURRENT_BINARY_DIR}/cranio.pc" @ONLY)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/cranio.pc" DESTINATION ${CMAKE_INSTALL_LIBDIR}/pkgconfig)

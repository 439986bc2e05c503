# libcranio_jni: the JNI shim of the Java binding (org.cranio.CranioNative), built by cpp_runtime's CMake
# (add_subdirectory) against the C ABI target `cranio` and the CLI's image decoder (cranio_image_io).
# Only jni.h / jni_md.h are needed (no libjvm to link): found from $JAVA_HOME or the javac on PATH.
find_program(CRANIO_JAVAC javac)
set(_jdk_hints "$ENV{JAVA_HOME}")
if(CRANIO_JAVAC)
  get_filename_component(_javac_real "${CRANIO_JAVAC}" REALPATH)
  get_filename_component(_jdk "${_javac_real}/../.." ABSOLUTE)
  list(APPEND _jdk_hints "${_jdk}")
endif()
find_path(CRANIO_JNI_INCLUDE jni.h HINTS ${_jdk_hints} PATH_SUFFIXES include NO_DEFAULT_PATH)
find_path(CRANIO_JNI_INCLUDE jni.h)  # Android NDK sysroot or a system JDK when no hint matched
find_path(CRANIO_JNI_MD_INCLUDE jni_md.h HINTS "${CRANIO_JNI_INCLUDE}" PATH_SUFFIXES linux darwin win32 NO_DEFAULT_PATH)
# Without a JDK the C++ runtime still builds; only the Java binding is left out (its test then says so).
if(NOT CRANIO_JNI_INCLUDE OR NOT CRANIO_JNI_MD_INCLUDE)
  message(WARNING "libcranio_jni (Java binding) not built: no JDK jni.h found (Debian: default-jdk-headless, "
                  "scripts/install_cpp_deps.sh; or set JAVA_HOME). -DCRANIO_BUILD_JNI=OFF silences this.")
  return()
endif()

add_library(cranio_jni SHARED src/main/native/cranio_jni.cc)
target_include_directories(cranio_jni SYSTEM PRIVATE "${CRANIO_JNI_INCLUDE}" "${CRANIO_JNI_MD_INCLUDE}")
target_link_libraries(cranio_jni PRIVATE cranio cranio_image_io)
target_compile_options(cranio_jni PRIVATE ${CRANIO_FLAGS})
# Found beside libcranio.so and libonnxruntime.so.1 (an install's lib/, an APK's lib/<abi>/).
set_target_properties(cranio_jni PROPERTIES BUILD_RPATH "$<TARGET_FILE_DIR:cranio>;${ONNXRUNTIME_ROOT}/lib"
                                            INSTALL_RPATH "$ORIGIN")
install(TARGETS cranio_jni LIBRARY DESTINATION ${CMAKE_INSTALL_LIBDIR})

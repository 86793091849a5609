# Builds the `pbrdf` Mitsuba plugin against the installed mitsuba/drjit wheels
# (their headers, libraries and instruction set), linked to the Rust core as a
# shared library, the same file Python loads (ctypes): one core per process.
cmake_minimum_required(VERSION 3.18)
project(pbrdf_mitsuba LANGUAGES CXX)

if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python 3.8 COMPONENTS Interpreter REQUIRED)
# The wheels' CMake package configs hold hard-coded build paths: ask Python.
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
    "import os, mitsuba, drjit, nanobind; print(os.path.dirname(mitsuba.__file__)); print(os.path.dirname(drjit.__file__)); print(os.path.dirname(nanobind.__file__))"
  OUTPUT_VARIABLE WHEEL_DIRS OUTPUT_STRIP_TRAILING_WHITESPACE RESULT_VARIABLE WHEEL_RC)
if(NOT WHEEL_RC EQUAL 0)
  message(FATAL_ERROR "pbrdf: mitsuba, drjit and nanobind must be importable by ${Python_EXECUTABLE}")
endif()
string(REPLACE "\n" ";" WHEEL_DIRS "${WHEEL_DIRS}")
list(GET WHEEL_DIRS 0 MI_DIR)
list(GET WHEEL_DIRS 1 DRJIT_DIR)
list(GET WHEEL_DIRS 2 NB_DIR)

# --- Rust core (cargo is incremental: it runs every build, rebuilds on change)
find_program(CARGO cargo HINTS $ENV{HOME}/.cargo/bin REQUIRED)
# The project's own target/ (shared with `cargo test`: the crate is compiled once).
set(CARGO_TARGET_DIR "${CMAKE_SOURCE_DIR}/target")
set(PBRDF_SHARED "${CARGO_TARGET_DIR}/release/libpbrdf.so")
add_custom_target(pbrdf_core ALL
  COMMAND "${CARGO}" build --release --lib --manifest-path "${CMAKE_SOURCE_DIR}/Cargo.toml"
          --target-dir "${CARGO_TARGET_DIR}"
  BYPRODUCTS "${PBRDF_SHARED}"
  WORKING_DIRECTORY "${CMAKE_SOURCE_DIR}"
  COMMENT "cargo build (Rust core)")

# Compiled against the wheel: its headers and libraries, run from
# site-packages next to the wheels. On x86-64 the wheels are built for
# x86-64-v3 (AVX2), and Dr.Jit's packet types change layout with the
# instruction set, so the plugin must match it; other processors (aarch64)
# use the compiler's default, as the wheels do.
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
  set(PBRDF_ARCH_FLAGS -march=x86-64-v3)
endif()
function(pbrdf_against_wheel target)
  set_target_properties(${target} PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON
    CXX_VISIBILITY_PRESET hidden
    INSTALL_RPATH "$ORIGIN/../../mitsuba;$ORIGIN/../../drjit"
    BUILD_RPATH "${MI_DIR};${DRJIT_DIR}")
  target_include_directories(${target} PRIVATE
    "${CMAKE_SOURCE_DIR}/include"
    "${MI_DIR}/include" "${DRJIT_DIR}/include"
    "${NB_DIR}/include" "${NB_DIR}/ext/robin_map/include")
  target_compile_options(${target} PRIVATE ${PBRDF_ARCH_FLAGS} -fno-math-errno -Wno-unused-parameter)
  target_link_libraries(${target} PRIVATE
    "${MI_DIR}/libmitsuba.so" "${DRJIT_DIR}/libdrjit-core.so"
    "${DRJIT_DIR}/libdrjit-extra.so" "${DRJIT_DIR}/libnanothread.so"
    pthread dl m)
endfunction()

# --- Mitsuba plugin (installed as <pkg>/plugins/pbrdf.so)
add_library(pbrdf MODULE cpp_plugin/pbrdf.cpp)
add_dependencies(pbrdf pbrdf_core)
set_target_properties(pbrdf PROPERTIES PREFIX "")
pbrdf_against_wheel(pbrdf)
# The core is found next to the package: lib/ from plugins/ and from replace/plugins/.
target_link_libraries(pbrdf PRIVATE "${PBRDF_SHARED}")
set_property(TARGET pbrdf APPEND PROPERTY INSTALL_RPATH "$ORIGIN/../lib" "$ORIGIN/../../lib")
set_property(TARGET pbrdf APPEND PROPERTY BUILD_RPATH "${CARGO_TARGET_DIR}/release")

# --- Scalar C++ harness for benchmarks and the stress suite (<pkg>/bin)
add_executable(pbrdf_harness bench/harness.cpp)
pbrdf_against_wheel(pbrdf_harness)
# The JIT lookup's gather limit (bench/jit.py)
add_executable(pbrdf_gathers bench/gathers.cpp)
pbrdf_against_wheel(pbrdf_gathers)

if(SKBUILD)
  install(TARGETS pbrdf LIBRARY DESTINATION pbrdf_mitsuba/plugins)
  # The same plugin under the built-in's name, for register(replace_builtin=True):
  # Mitsuba loads a plugin by file name, and the loader must see a distinct file.
  install(FILES "$<TARGET_FILE:pbrdf>" DESTINATION pbrdf_mitsuba/replace/plugins RENAME measured_polarized.so)
  install(TARGETS pbrdf_harness pbrdf_gathers RUNTIME DESTINATION pbrdf_mitsuba/bin)
  install(FILES "${PBRDF_SHARED}" DESTINATION pbrdf_mitsuba/lib)
  install(FILES "${CMAKE_SOURCE_DIR}/include/pbrdf.h" DESTINATION pbrdf_mitsuba/include)
endif()

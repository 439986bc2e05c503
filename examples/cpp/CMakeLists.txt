# Embeds the installed cranio runtime: cmake -S . -B build -DCMAKE_PREFIX_PATH=<cranio install prefix>
cmake_minimum_required(VERSION 3.16)
project(cranio_cpp_example LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(cranio 0.1 REQUIRED)
find_package(PNG REQUIRED)
add_executable(cranio_cpp_example main.cc)
target_link_libraries(cranio_cpp_example PRIVATE cranio::cranio PNG::PNG)

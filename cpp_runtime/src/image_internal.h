// Internals of PrepareImage (image.cc) that the unit tests reach: the name of the vector kernel in use and
// a switch to force the portable loops, so tests/test_image.cc can hold both against the block rule.
#pragma once

namespace cranio::detail {

// "ssse3" where PrepareImage's k = 2 downscale of 8-bit RGB/BGR/RGBA/BGRA runs the SSSE3 kernel (x86 with
// GCC/Clang and a CPU that has it), else "scalar" (every other build, arm64 included).
const char* DownscaleKernel();
// Tests only: false makes PrepareImage use the portable loops even where the vector kernel exists.
void SetDownscaleSimd(bool enabled);

}  // namespace cranio::detail

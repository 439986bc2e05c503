// Embedding the cranio C++ API: load a bundle, decode an 8-bit PNG with libpng's simplified API, predict,
// print each face's skull coefficients (one JSON line) and write the first skull as OBJ.
// Usage: cranio_cpp_example BUNDLE_DIR IMAGE.png [OUT.obj]
#include <png.h>

#include <cstdio>
#include <iostream>
#include <vector>

#include "cranio/cranio.h"

int main(int argc, char** argv) {
  if (argc < 3) {
    std::cerr << "usage: cranio_cpp_example BUNDLE_DIR IMAGE.png [OUT.obj]\n";
    return 2;
  }
  // Decode to tightly packed RGBA (the layout of an Android ARGB_8888 Bitmap / iOS CGImage buffer).
  png_image image{};
  image.version = PNG_IMAGE_VERSION;
  if (!png_image_begin_read_from_file(&image, argv[2])) {
    std::cerr << argv[2] << ": " << image.message << "\n";
    return 4;
  }
  image.format = PNG_FORMAT_RGBA;
  std::vector<uint8_t> pixels(PNG_IMAGE_SIZE(image));
  if (!png_image_finish_read(&image, nullptr, pixels.data(), 0, nullptr)) {
    std::cerr << argv[2] << ": " << image.message << "\n";
    return 4;
  }
  try {
    cranio::PredictorOptions options;
    options.bundle_path = argv[1];
    options.num_threads = 1;
    options.Validate();
    std::unique_ptr<cranio::Predictor> predictor = cranio::Predictor::Create(options);
    std::vector<cranio::Face> faces = predictor->Predict(
        cranio::ImageView::RGBA(pixels.data(), int(image.width), int(image.height), std::size_t(image.width) * 4));
    std::printf("{\"faces\": [");
    for (std::size_t i = 0; i < faces.size(); ++i) {
      std::printf("%s{\"score\": %.9g, \"skull_coeffs\": [", i ? ", " : "", faces[i].score);
      for (std::size_t c = 0; c < faces[i].skull_coeffs.size(); ++c)
        std::printf("%s%.9g", c ? ", " : "", faces[i].skull_coeffs[c]);  // %.9g round-trips float32
      std::printf("], \"num_skull_vertices\": %zu}", faces[i].skull.num_vertices());
    }
    std::printf("]}\n");
    if (faces.empty()) return 3;
    if (argc > 3) faces[0].skull.Save(argv[3]);
  } catch (const cranio::Error& e) {
    std::cerr << "cranio: " << e.what() << "\n";
    return 2;
  }
  return 0;
}

// libFuzzer target: cranio-cli's image decoding (PNG via libpng, JPEG via libjpeg-turbo, EXIF orientation)
// followed by the library's image preparation, on arbitrary bytes.
#include <cstdint>

#include "cranio/cranio.h"
#include "image_io.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    cranio_io::DecodedImage img = cranio_io::DecodeImage(data, size, "fuzz");
    cranio::PreparedImage p = cranio::PrepareImage(img.View());
    volatile uint8_t sink = p.size() ? p.data[p.size() - 1] : 0;
    (void)sink;
  } catch (const cranio_io::ImageReadError&) {
  } catch (const cranio::Error&) {
  }
  return 0;
}

// libFuzzer target: cranio-cli's image decoding (cv::imdecode behind cranio's header checks) followed by
// the library's image preparation, on arbitrary bytes. Headers over 2^22 pixels are refused before
// decoding (the CLI's limit is 2^28): a few hundred bytes declaring a huge JPEG would otherwise make
// every run a grey-filled 90 Mpx decode under ASan, a timeout rather than a finding.
#include <cstdint>

#include "cranio/cranio.h"
#include "image_io.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  try {
    cranio_io::DecodedImage img = cranio_io::DecodeImage(data, size, "fuzz", uint64_t(1) << 22);
    cranio::PreparedImage p = cranio::PrepareImage(img.View());
    volatile uint8_t sink = p.size() ? p.data[p.size() - 1] : 0;
    (void)sink;
  } catch (const cranio_io::ImageReadError&) {
  } catch (const cranio::Error&) {
  }
  return 0;
}

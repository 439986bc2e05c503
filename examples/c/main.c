/* Embedding the cranio C ABI (what JNI / Swift bindings wrap): decode an 8-bit PNG with libpng's
 * simplified API, predict, print each face's skull coefficients (one JSON line), save the first skull.
 * Usage: cranio_c_example BUNDLE_DIR IMAGE.png [OUT.obj] */
#include <png.h>
#include <stdio.h>
#include <stdlib.h>

#include "cranio/cranio_c.h"

int main(int argc, char** argv) {
  if (argc < 3) {
    fprintf(stderr, "usage: cranio_c_example BUNDLE_DIR IMAGE.png [OUT.obj]\n");
    return 2;
  }
  png_image image = {0};
  image.version = PNG_IMAGE_VERSION;
  if (!png_image_begin_read_from_file(&image, argv[2])) {
    fprintf(stderr, "%s: %s\n", argv[2], image.message);
    return 4;
  }
  image.format = PNG_FORMAT_RGB;
  unsigned char* pixels = malloc(PNG_IMAGE_SIZE(image));
  if (!pixels || !png_image_finish_read(&image, NULL, pixels, 0, NULL)) {
    fprintf(stderr, "%s: %s\n", argv[2], pixels ? image.message : "out of memory");
    free(pixels);
    return 4;
  }

  cranio_options* options = cranio_options_create();
  cranio_options_set_bundle_path(options, argv[1]);
  cranio_options_set_num_threads(options, 1);
  cranio_predictor* predictor = NULL;
  if (cranio_predictor_create(options, &predictor) != CRANIO_OK) {
    fprintf(stderr, "cranio: %s\n", cranio_last_error());
    cranio_options_destroy(options);
    free(pixels);
    return 2;
  }
  cranio_options_destroy(options);

  cranio_image view = {pixels, (int32_t)image.width, (int32_t)image.height, (size_t)image.width * 3, CRANIO_PIXEL_RGB8};
  cranio_result* result = NULL;
  int rc = 0;
  if (cranio_predict(predictor, &view, &result) != CRANIO_OK) {
    fprintf(stderr, "cranio: %s\n", cranio_last_error());
    rc = 4;
  } else {
    int32_t n = cranio_result_num_faces(result);
    printf("{\"faces\": [");
    for (int32_t i = 0; i < n; ++i) {
      int32_t count = 0, nv = 0;
      const float* coeffs = cranio_result_skull_coeffs(result, i, &count);
      cranio_result_skull_vertices(result, i, &nv);
      printf("%s{\"score\": %.9g, \"skull_coeffs\": [", i ? ", " : "", cranio_result_score(result, i));
      for (int32_t c = 0; c < count; ++c) printf("%s%.9g", c ? ", " : "", coeffs[c]);
      printf("], \"num_skull_vertices\": %d}", nv);
    }
    printf("]}\n");
    if (n == 0) rc = 3;
    if (n > 0 && argc > 3 && cranio_result_save_skull(result, 0, argv[3]) != CRANIO_OK) {
      fprintf(stderr, "cranio: %s\n", cranio_last_error());
      rc = 4;
    }
    cranio_result_destroy(result);
  }
  cranio_predictor_destroy(predictor);
  free(pixels);
  return rc;
}

// Error classes of the browser runtime, named as in the Python runtime (cranio.errors).

/** Base class: every error the runtime raises on purpose is a CranioError with a message naming the problem. */
export class CranioError extends Error {
  constructor(message) {
    super(message);
    this.name = this.constructor.name;
  }
}

/** The bundle is missing, unreadable, tampered with or does not match its manifest. */
export class BundleError extends CranioError {}

/** The image cannot be used (wrong type, no pixels, too large, undecodable). */
export class ImageError extends CranioError {}

/** Predictor options out of range. */
export class OptionsError extends CranioError {}

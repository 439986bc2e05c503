package org.cranio;

/**
 * A failed C ABI call: {@link #status()} is its {@code cranio_status}, the message is
 * {@code cranio_last_error()}'s text (it names the file, field or value and the problem).
 */
public class CranioException extends RuntimeException {
  private static final long serialVersionUID = 1L;
  private final Status status;

  public CranioException(Status status, String message) {
    super(message);
    this.status = status;
  }

  // Called from the JNI shim with the raw status code.
  CranioException(int code, String message) {
    this(Status.fromCode(code), message);
  }

  public Status status() {
    return status;
  }
}

"""Exception types of the cranio runtime.

Every error names what was wrong and where, so a user can fix the input without reading the source.
All of them are ``ValueError`` subclasses (bad input, not a bug) except ``CranioError`` itself.
"""


class CranioError(Exception):
    """Base class of every error raised on purpose by the cranio runtime."""


class BundleError(CranioError, ValueError):
    """A model bundle is missing, incomplete, tampered with or inconsistent with its manifest."""


class ImageError(CranioError, ValueError):
    """An image could not be read or has an unsupported dtype, shape or content."""


class ScanError(CranioError, ValueError):
    """A 3D face scan (OBJ/PLY/STL) could not be read or is unusable."""


class NoFaceInScan(ScanError):
    """A scan was read but holds no face ("no face found in scan: <reason>"); the CLI exits with 3."""


class OptionsError(CranioError, ValueError):
    """A predictor option is out of range or of the wrong type."""


class OutputError(CranioError):
    """An output file could not be written (folder not creatable or writable, disk full, name clash)."""

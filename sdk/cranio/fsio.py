"""Files in and out, safe against hostile folders (issue #14).

Inputs: only regular files are read, never more than a limit. The file is opened ``O_NONBLOCK`` and
checked with ``fstat`` before any read, so a FIFO without a writer, ``/dev/zero`` or a socket is refused
at once instead of hanging or filling memory.

Outputs: :class:`OutputDir` writes every file of one input under a fresh, unguessable temporary name
created with ``O_CREAT | O_EXCL | O_NOFOLLOW`` inside the output folder (opened once, used by
descriptor), fsyncs it, and only when all of them are written renames them into place. A symlink planted
at any name is never followed (``rename`` replaces the link itself); on any failure the temporaries are
removed, so no skull is left without its JSON and no ``.partial`` file is left behind.
"""
from __future__ import annotations

import errno
import os
import secrets
import stat
from pathlib import Path
from typing import Dict, List, Optional, Type, Union

from .errors import CranioError, OutputError

#: inputs larger than this are refused before reading (as cranio-cli's kMaxInputBytes)
MAX_INPUT_BYTES = 1 << 30

PathLike = Union[str, os.PathLike]
_O_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_O_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
_O_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_O_DIRECTORY = getattr(os, "O_DIRECTORY", 0)
_O_BINARY = getattr(os, "O_BINARY", 0)
_TMP_PREFIX = ".cranio-"


def display(p: PathLike) -> str:
    """A path as valid UTF-8 text: bytes that are not UTF-8 (kept by Python as surrogates) become U+FFFD."""
    s = os.fspath(p)
    if isinstance(s, bytes):
        return s.decode("utf-8", "replace")
    return s.encode("utf-8", "surrogateescape").decode("utf-8", "replace")


def input_problem(path: PathLike) -> Optional[str]:
    """Why ``path`` cannot be read as an input file, or None when it is (or links to) a regular file."""
    p = os.fspath(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        return "broken symbolic link (its target does not exist)" if os.path.islink(p) else "file not found"
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "symbolic link loop"
        return f"cannot read file ({e.strerror or e})"
    if stat.S_ISDIR(st.st_mode):
        return "is a directory, not a file"
    if not stat.S_ISREG(st.st_mode):
        return f"not a regular file ({_kind(st.st_mode)})"
    return None


def _kind(mode: int) -> str:
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a plain file"


def read_regular_file(path: PathLike, limit: int = MAX_INPUT_BYTES,
                      error: Type[Exception] = CranioError, follow_symlinks: bool = True) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes; otherwise ``error("<path>: <problem>")``.
    ``follow_symlinks=False``: a symlink is refused too (O_NOFOLLOW), for files the program owns."""
    name = display(path)
    try:
        fd = os.open(os.fspath(path), os.O_RDONLY | _O_NONBLOCK | _O_CLOEXEC | _O_BINARY
                     | (0 if follow_symlinks else _O_NOFOLLOW))
    except OSError:
        raise error(f"{name}: {input_problem(path) or 'cannot open file'}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            why = "is a directory, not a file" if stat.S_ISDIR(st.st_mode) else f"not a regular file ({_kind(st.st_mode)})"
            raise error(f"{name}: {why}")
        if st.st_size > limit:
            raise error(f"{name}: is {st.st_size} bytes, more than the limit of {limit}")
        chunks: List[bytes] = []
        total = 0
        while True:  # the size can change under us: read to EOF, never past the limit
            b = os.read(fd, min(1 << 24, limit + 1 - total))
            if not b:
                break
            chunks.append(b)
            total += len(b)
            if total > limit:
                raise error(f"{name}: grew past the limit of {limit} bytes while being read")
        return b"".join(chunks)
    except OSError as e:
        raise error(f"{name}: cannot read file ({e.strerror or e})") from None
    finally:
        os.close(fd)


class OutputDir:
    """An output folder, created if needed, that files are written into safely (see the module doc)."""

    def __init__(self, path: PathLike, create: bool = True):
        self.path = Path(path)
        self.label = display(self.path)
        try:
            if create:
                self.path.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise OutputError(f"output folder {self.label}: exists and is not a directory") from None
        except OSError as e:
            raise OutputError(f"output folder {self.label}: cannot be created ({e.strerror or e})") from None
        if not self.path.is_dir():
            why = "exists and is not a directory" if self.path.exists() else "does not exist"
            raise OutputError(f"output folder {self.label}: {why}")
        try:
            self._fd = os.open(self.path, os.O_RDONLY | _O_DIRECTORY | _O_CLOEXEC) if _O_DIRECTORY else None
        except OSError as e:
            raise OutputError(f"output folder {self.label}: cannot be opened ({e.strerror or e})") from None
        self.probe()

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "OutputDir":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _open_tmp(self) -> tuple:
        for _ in range(16):
            tmp = f"{_TMP_PREFIX}{secrets.token_hex(8)}.tmp"
            try:
                flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _O_NOFOLLOW | _O_CLOEXEC | _O_BINARY
                if self._fd is not None:
                    return tmp, os.open(tmp, flags, 0o644, dir_fd=self._fd)
                return tmp, os.open(self.path / tmp, flags, 0o644)
            except FileExistsError:
                continue
        raise OutputError(f"output folder {self.label}: cannot create a temporary file")

    def _unlink(self, name: str) -> None:
        try:
            if self._fd is not None:
                os.unlink(name, dir_fd=self._fd)
            else:
                os.unlink(self.path / name)
        except OSError:
            pass

    def probe(self) -> None:
        """Fail now, naming the folder, if nothing can be created in it (read-only, no permission)."""
        try:
            tmp, fd = self._open_tmp()
        except OSError as e:
            raise OutputError(f"output folder {self.label}: cannot be written ({e.strerror or e})") from None
        os.close(fd)
        self._unlink(tmp)

    def write_all(self, files: Dict[str, bytes]) -> None:
        """Write ``{file name: bytes}`` all or nothing: every file is complete on disk before any is renamed."""
        done: List[tuple] = []
        current = ""
        try:
            for name in files:
                current = name
                if "/" in name or os.sep in name or name in ("", ".", ".."):
                    raise OutputError(f"{self.label}: invalid output name {name!r}")
                try:
                    st = os.lstat(name, dir_fd=self._fd) if self._fd is not None else os.lstat(self.path / name)
                except FileNotFoundError:
                    continue
                if stat.S_ISDIR(st.st_mode):  # checked first: a rename onto it would fail half-way through
                    raise OutputError(f"output {display(self.path / name)}: is a directory")
            for name, data in files.items():
                current = name
                tmp, fd = self._open_tmp()
                done.append((tmp, name))
                try:
                    view = memoryview(data)
                    while view:
                        n = os.write(fd, view)
                        view = view[n:]
                    os.fsync(fd)
                finally:
                    os.close(fd)
            for tmp, name in done:
                current = name
                if self._fd is not None:
                    os.replace(tmp, name, src_dir_fd=self._fd, dst_dir_fd=self._fd)
                else:
                    os.replace(self.path / tmp, self.path / name)
        except OSError as e:
            for tmp, _ in done:
                self._unlink(tmp)
            where = display(self.path / current)
            raise OutputError(f"output {where}: cannot be written ({e.strerror or e})") from None
        except BaseException:
            for tmp, _ in done:
                self._unlink(tmp)
            raise
        if self._fd is not None:
            try:
                os.fsync(self._fd)  # the renames themselves survive a crash
            except OSError:
                pass


def write_file(path: PathLike, data: bytes) -> None:
    """Write one file safely (as :class:`OutputDir` does) into its existing folder."""
    p = Path(path)
    with OutputDir(p.parent if str(p.parent) else ".", create=False) as d:
        d.write_all({p.name: data})

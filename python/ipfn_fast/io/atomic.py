"""Atomic file writing: a file appears complete under its name, or not at all.

Every writer of the package (point clouds, model weights and their JSON) goes through one of

- :func:`atomic_write`: yields an open file object on a temporary file;
- :func:`atomic_path`: yields the temporary file's path, for libraries that insist on opening
  the file themselves (``safetensors.save_file``, ``laspy``'s writers, ...).

The temporary file lives in the target's directory (so the final rename stays within one file
system, which POSIX makes atomic), is flushed and fsynced before the rename, and is removed on
any exception, ``KeyboardInterrupt`` included. With ``force=True`` the rename is ``os.replace``;
without it, ``os.link`` puts the file in place, which fails rather than clobbers a file that
appeared while we were writing (the target is also checked before writing starts). The
finished file gets the permissions a newly created file would get from the user's umask
(``0o666 & ~umask``), not the 0600 that ``tempfile.mkstemp`` uses.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["atomic_path", "atomic_write", "current_umask"]


def current_umask() -> int:
    """The process umask, read without changing it where the platform allows.

    ``os.umask`` can only be read by setting it, which is process-wide: another thread
    creating a file between the two calls would get mode 0666/0777. Linux (>= 4.7) reports
    the umask in ``/proc/self/status``, so that is tried first.
    """
    with (contextlib.suppress(OSError, ValueError, IndexError),
          open("/proc/self/status", encoding="ascii", errors="replace") as fh):
        for line in fh:
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _refuse_existing(path: Path) -> FileExistsError:
    return FileExistsError(
        errno.EEXIST, f"{path}: file exists (use force=True / --force to overwrite)", str(path)
    )


def _prepare(path: str | os.PathLike, force: bool) -> tuple[Path, Path]:
    """Checks the target before anything is written; returns (path, its directory)."""
    path = Path(path)
    directory = path.parent
    if not directory.is_dir():
        raise FileNotFoundError(
            errno.ENOENT, f"{directory}: output directory does not exist", str(directory)
        )
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, f"{path}: is a directory", str(path))
    # Checked now so a long write is not wasted; checked again (atomically) when committing.
    if not force and os.path.lexists(path):
        raise _refuse_existing(path)
    return path, directory


def _mkstemp(path: Path, directory: Path) -> tuple[int, Path]:
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    return fd, Path(name)


def _chmod_like_new(fd: int) -> None:
    """mkstemp creates 0600; give the file what ``open(path, "w")`` would have given it."""
    if hasattr(os, "fchmod"):  # not on Windows, where mode bits barely apply
        os.fchmod(fd, 0o666 & ~current_umask())


def _commit(tmp: Path, path: Path, directory: Path, force: bool) -> None:
    """Renames the finished temporary onto ``path`` (no overwrite unless ``force``)."""
    if force:
        os.replace(tmp, path)
    else:
        # A hard link fails if ``path`` appeared while we were writing, where os.replace
        # would silently clobber it; file systems without hard links fall back to a check.
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise _refuse_existing(path) from None
        except OSError:
            if os.path.lexists(path):
                raise _refuse_existing(path) from None
            os.replace(tmp, path)
        else:
            os.unlink(tmp)
    # Persist the directory entry too, where the platform allows opening a directory.
    with contextlib.suppress(OSError, AttributeError):
        dir_fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


@contextlib.contextmanager
def atomic_write(
    path: str | os.PathLike,
    *,
    force: bool = False,
    binary: bool = True,
    encoding: str = "utf-8",
) -> Iterator[IO[Any]]:
    """Writes ``path`` atomically through a file object.

    Example::

        with atomic_write("out.json", binary=False) as fh:
            fh.write(text)

    Args:
        path: the destination file; its directory must exist.
        force: replace an existing ``path``; otherwise an existing file is an error.
        binary: yield a binary file object (``"wb"``); False yields text (``"w"``).
        encoding: text encoding when ``binary`` is False.

    Yields:
        a file object on a temporary file beside ``path``; it is flushed, fsynced, closed
        and renamed onto ``path`` when the ``with`` block ends without an exception.

    Raises:
        FileExistsError: ``path`` exists (when entering, or when committing) and ``force``
            is False; the message names the path.
        FileNotFoundError: the directory of ``path`` does not exist.
    """
    path, directory = _prepare(path, force)
    fd, tmp = _mkstemp(path, directory)
    try:
        _chmod_like_new(fd)
        mode = "wb" if binary else "w"
        with os.fdopen(fd, mode, **({} if binary else {"encoding": encoding})) as fh:
            fd = -1  # owned by fh now
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        _commit(tmp, path, directory, force)
    except BaseException:
        if fd >= 0:
            with contextlib.suppress(OSError):
                os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, force: bool = False) -> Iterator[Path]:
    """Writes ``path`` atomically through a temporary file name.

    For libraries that open the output themselves::

        with atomic_path("model.safetensors", force=True) as tmp:
            save_file(tensors, str(tmp))

    The temporary exists (empty) when the block starts; whatever the block writes to it is
    fsynced and renamed onto ``path`` when the block ends without an exception. Same
    arguments, permissions and errors as :func:`atomic_write`.

    Yields:
        the temporary file's :class:`~pathlib.Path`, in the directory of ``path``.
    """
    path, directory = _prepare(path, force)
    fd, tmp = _mkstemp(path, directory)
    try:
        try:
            _chmod_like_new(fd)
        finally:
            os.close(fd)
        yield tmp
        # The library closed its own handle; reopen to push its data to the disk. Some
        # libraries (safetensors) replace the file rather than write into it, which brings
        # back 0600, hence the second chmod.
        fd = os.open(tmp, os.O_RDONLY)
        try:
            _chmod_like_new(fd)
            os.fsync(fd)
        finally:
            os.close(fd)
        _commit(tmp, path, directory, force)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise

"""Reading an input's text files (labels, poses, timestamps, calibration) with errors that name them.

A damaged disk or a wrong file hands a reader random bytes: that must be an
:class:`~dynfilter.errors.InputError` naming the file and what was expected (a reader's
``read(i)`` then skips that frame, see :func:`~dynfilter.frame_source.frame_reader`),
never a ``UnicodeDecodeError`` that ends the run with a traceback.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import InputError

__all__ = ["read_text", "read_text_lines", "present_file", "present_folder", "readable_file"]


def present_file(path: Path, expected: str = "a text file") -> Path | None:
    """``path`` if it is a file, None if nothing is at that name; an InputError if something else is
    there (a folder, a FIFO, a broken link): present but unusable is never the same as missing."""
    return _present(Path(path), Path.is_file, "file", expected)


def present_folder(path: Path, expected: str) -> Path | None:
    """:func:`present_file` for a folder."""
    return _present(Path(path), Path.is_dir, "folder", expected)


def _present(path: Path, is_kind, noun: str, expected: str) -> Path | None:
    if is_kind(path):
        return path
    if os.path.lexists(path):
        raise InputError(
            f"{path}: exists but is not a readable {noun} ({_what_is(path)}); expected {expected}, "
            f"or nothing at that name"
        )
    return None


def readable_file(path: Path, what: str) -> Path:
    """``path``, checked before it is opened: an InputError when something other than a regular file is
    there (opening a FIFO blocks until someone writes to it: a run would hang). A missing file passes:
    the reader's own error says what it expected."""
    path = Path(path)
    if os.path.lexists(path) and not path.is_file():
        raise InputError(f"{path}: the {what} is {_what_is(path)}, not a regular file")
    return path


def _what_is(path: Path) -> str:
    if path.is_symlink() and not path.exists():
        return f"a broken symbolic link to {os.readlink(path)}"
    mode = path.stat().st_mode
    kinds = ((stat.S_ISDIR, "a folder"), (stat.S_ISREG, "a file"), (stat.S_ISFIFO, "a named pipe (FIFO)"))
    kinds += ((stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))
    return next((name for test, name in kinds if test(mode)), "not a file or folder")


def read_text(path: Path, what: str, expected: str) -> str:
    """The text of ``path`` (UTF-8, a byte-order mark dropped), a ``what`` file holding ``expected``;
    InputError when it cannot be read or is not UTF-8 text."""
    path = readable_file(path, what)
    try:
        return path.read_text(encoding="utf-8-sig")  # (a byte-order mark: Windows editors)
    except UnicodeDecodeError as error:
        raise InputError(
            f"{path}: not a UTF-8 text {what} (byte {error.start} cannot be decoded); expected {expected}"
        ) from None
    except OSError as error:
        raise InputError(f"{path}: cannot read the {what} ({error})") from error


def read_text_lines(path: Path, what: str, expected: str) -> list[str]:
    """:func:`read_text`'s lines."""
    return read_text(path, what, expected).splitlines()

"""Reading an input's text files (labels, poses, timestamps, calibration) with errors that name them.

A damaged disk or a wrong file hands a reader random bytes: that must be an
:class:`~dynfilter.errors.InputError` naming the file and what was expected (a reader's
``read(i)`` then skips that frame, see :func:`~dynfilter.frame_source.frame_reader`),
never a ``UnicodeDecodeError`` that ends the run with a traceback.
"""

from __future__ import annotations

from pathlib import Path

from .errors import InputError

__all__ = ["read_text", "read_text_lines"]


def read_text(path: Path, what: str, expected: str) -> str:
    """The text of ``path`` (UTF-8, a byte-order mark dropped), a ``what`` file holding ``expected``;
    InputError when it cannot be read or is not UTF-8 text."""
    path = Path(path)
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

"""Errors a user can fix. The CLI prints them without a traceback and exits with code 2."""

from __future__ import annotations

import difflib
from pathlib import Path

__all__ = [
    "UserError",
    "ConfigError",
    "ConfigErrors",
    "InputError",
    "CorruptFrame",
    "PluginError",
    "RunTerminated",
    "did_you_mean",
    "note_stopped",
    "stopped_outputs",
]


class UserError(Exception):
    """Something the user can fix: a config, a file, a missing dependency or model."""


class ConfigError(UserError):
    """A pipeline config that does not validate. Names the file, the table and the key."""

    def __init__(
        self, message: str, *, file: str | Path | None = None, table: str | None = None, key: str | None = None
    ):
        where = []
        if file is not None:
            where.append(str(file))
        if table is not None:
            where.append(f"[{table}]" if key is None else f"[{table}] {key}")
        elif key is not None:
            where.append(key)
        super().__init__(f"{': '.join(where)}: {message}" if where else message)
        self.file, self.table, self.key = file, table, key
        self.detail = message  # the message without the location


class ConfigErrors(ConfigError):
    """Every error found in one config, reported at once (one line each)."""

    def __init__(self, errors: list[ConfigError]):
        self.errors = list(errors)
        if len(self.errors) == 1:
            only = self.errors[0]
            super().__init__(only.detail, file=only.file, table=only.table, key=only.key)
            return
        UserError.__init__(
            self, f"{len(self.errors)} errors in the config:\n" + "\n".join(f"  {error}" for error in self.errors)
        )
        self.file, self.table, self.key, self.detail = self.errors[0].file, None, None, str(self)


class InputError(UserError):
    """An input file (scan, image, calibration, model, recording) that cannot be used."""


class CorruptFrame(InputError):
    """Frame ``index`` of a recording exists but cannot be read (a truncated scan, an undecodable image).

    A recorded sensor's ``read(i)`` raises it; a sensor that streams its frames yields the
    instance in the frame's place. The core's frame source then applies ``[pipeline]
    on_corrupt_frame``: the frame is skipped and counted, or the run stops with this error.
    The message names the file (or the message) and what was expected.
    """

    def __init__(self, message: str, *, index: int | None = None):
        super().__init__(message)
        self.index = index


class PluginError(UserError):
    """A plugin returned something unusable (a NaN or non-rigid pose, a non-finite map).

    Not a user's mistake, nor a bug of the core: the message names the plugin and its
    distribution, whose authors can fix it; the CLI exits with code 2 as for a user error.
    """


def did_you_mean(word: str, choices) -> str:
    """A ' (did you mean 'x'?)' suffix when ``word`` is close to one of ``choices``."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


class RunTerminated(KeyboardInterrupt):
    """SIGTERM (systemd, docker stop, kill): the run stops as after Ctrl-C, flushing its outputs."""


def note_stopped(stop: KeyboardInterrupt, outputs: str) -> None:
    """Say on a stopping signal's exception what its run (or batch) had written when it stopped, as
    the end of the command line's last words: ``"after 12 frames; the outputs in runs/x cover them"``."""
    stop.stopped_outputs = outputs


def stopped_outputs(stop: BaseException | None) -> str | None:
    """What :func:`note_stopped` said of the outputs; None when the signal came before any run had
    started its outputs (at start-up: loading the config, setting up the sensor or the models)."""
    return getattr(stop, "stopped_outputs", None)

"""dynfilter: dynamic-object filtering in front of any point-cloud SLAM."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("dynfilter")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

__all__ = ["__version__", "hookimpl", "Option", "Provider"]

# Imported on first use: ``import dynfilter.cli`` stays light (numpy comes with the first
# command that needs it), so a Ctrl-C during start-up reaches the CLI's handler.
_LAZY = {"hookimpl": ".hookspecs", "Option": ".providers", "Provider": ".providers"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

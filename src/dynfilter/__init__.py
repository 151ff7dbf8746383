"""dynfilter: dynamic-object filtering in front of any point-cloud SLAM."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("dynfilter")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"

from .hookspecs import hookimpl  # noqa: E402
from .providers import Option, Provider  # noqa: E402

__all__ = ["__version__", "hookimpl", "Option", "Provider"]

"""dexvla: a Vision-Language-Action toolbox (Dexdata datasets, modular VLA policies, training, serving)."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("dostwins-dexvla")  # the one distribution both packages ship in
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"

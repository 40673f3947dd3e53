"""vsplam.datasets: the data layer shared by every other vsplam package.

Camera models (:mod:`.camera`), pose conventions (:mod:`.poses`), the map data model
(:mod:`.mapdata`), the MCAP log format (:mod:`.log`), dataset importers
(:mod:`.importers`) and exporters (:mod:`.exporters`).

Nothing in this package imports ``vsplam.frontend``, ``vsplam.backend``, ``vsplam.planning``
or ``vsplam.tools`` (a test enforces it).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vsplam")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

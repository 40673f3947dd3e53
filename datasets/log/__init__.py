"""The vsplam log format: MCAP files with Foxglove protobuf schemas plus a few project schemas.

- :mod:`.topics` owns the topic names.
- :mod:`.schemas` defines the project's protobuf messages (tracking stats, feature tracks, map
  snapshots, plans, world descriptions).
- :mod:`.messages` converts between vsplam objects and messages.
- :mod:`.writer` writes logs atomically; :mod:`.reader` reads them, including damaged ones;
  :mod:`.recover` salvages the readable part of a damaged log.
- :mod:`.access` reads typed data (images, calibration, poses) from vsplam logs and ROS 2 bags.
"""

from vsplam.datasets.log.reader import Damage, LogMessage, LogReader
from vsplam.datasets.log.writer import LogWriter

__all__ = ["Damage", "LogMessage", "LogReader", "LogWriter"]

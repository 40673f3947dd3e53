"""A synthetic world and camera simulator with exact ground truth.

- :mod:`.world`: piecewise-planar indoor worlds (floor, walls, boxes, pillars, ceiling), their
  2D footprint for the planner, random worlds, and a YAML description that round-trips.
- :mod:`.textures`: deterministic multi-scale procedural textures (and photo textures).
- :mod:`.robot`: unicycle poses, the camera mount, and trajectories (patterns, TUM, plans).
- :mod:`.render`: the renderer (z-buffered planar tiles warped by OpenCV, mip-mapped).
- :mod:`.simulate`: turning a world and a trajectory into a camera log.
"""

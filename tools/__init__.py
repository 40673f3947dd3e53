"""vsplam.tools: orchestration and the ``vsplam`` command line. May import every package."""

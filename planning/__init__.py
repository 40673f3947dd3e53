"""vsplam.planning: SLAM-aware path and velocity planning on reconstructed maps.
Imports only ``vsplam.datasets``."""

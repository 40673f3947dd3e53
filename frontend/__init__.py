"""vsplam.frontend: the PTAM-style image frontend (FAST pyramid, patch search, tracking,
initialization, keyframes, epipolar point creation, relocalization). Imports only
``vsplam.datasets``."""

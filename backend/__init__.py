"""vsplam.backend: GTSAM bundle adjustment (local and global BA) on the frontend's keyframes.
Imports ``vsplam.datasets`` and the frontend's keyframe interface."""

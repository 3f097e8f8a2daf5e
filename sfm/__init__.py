"""Global structure from motion on point tracks (numpy, scipy, OpenCV only)."""

"""bathyslam: offline SLAM for multibeam sonar surveys with PCSS loop detection."""

__version__ = "0.1.0"

"""neurocs: the shared core (KITTI I/O, geometry, PnP, evaluation, config, artifact cache, CLI)."""

__version__ = "0.1.0"

"""needle-console backend: plant, safety, control, estimation, runtime loop and API."""

__version__ = "0.1.0"

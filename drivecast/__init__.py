"""drivecast: Waymo driving logs into a feature store and learned car-following models."""

__version__ = "0.1.0"

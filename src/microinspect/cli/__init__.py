"""microinspect.cli."""

"""microinspect.io."""

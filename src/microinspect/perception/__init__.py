"""microinspect.perception."""

"""microinspect.pipeline."""

"""microinspect.evaluation."""

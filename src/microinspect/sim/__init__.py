"""microinspect.sim."""

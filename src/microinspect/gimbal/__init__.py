"""microinspect.gimbal."""

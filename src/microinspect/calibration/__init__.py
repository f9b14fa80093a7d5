"""microinspect.calibration."""

"""``microinspect fly``: the pipeline on a real drone (configuration, readiness checks, the flight runner)."""

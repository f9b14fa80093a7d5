"""Planning in the navigation image: window size, partitioning (Algorithm 1), visit order, per-window depth."""

from microinspect.planning.depth import WindowDepth, WindowDepths, window_depth, window_depths  # noqa: F401
from microinspect.planning.partition import (  # noqa: F401
    PartitionConfigError,
    Window,
    WindowSize,
    gimbal_travel_rad,
    mask_coverage,
    partition_complete,
    partition_fast,
    partition_reference,
    visit_order,
    window_boxes,
    window_centers_uv,
    window_size,
)

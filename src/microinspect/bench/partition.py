"""``microinspect bench partition``: Algorithm 1's reference loop against the vectorised partitioner.

Both run on the same synthetic 640x480 navigation masks (a tree trunk and a car body side, from
:mod:`microinspect.planning.synthetic`) with the simulation rig's window (38x21 px), overlap 0 and occupancy 0.5
(the simulation defaults). Each is timed over repeated runs and the median is reported, so a busy machine slows
both alike; the windows are checked for identity, and the share of mask pixels inside the windows is reported for
the paper's partitioning and the coverage-complete variant. ``--large`` adds a 2560x1920 view of the car (a
4x finer navigation camera, same window in pixels), where the per-window cost of the reference loop dominates.

The fast partitioner returns a :class:`~microinspect.planning.partition.WindowSet`, whose :class:`Window` objects
are made on first access; ``fast+list ms`` also times making all of them (``list(partition_fast(...))``), what a
consumer that iterates every window pays in all.

Each partitioner is timed back to back, with warm caches (what ``timeit`` measures). A single call after other
work has flushed the CPU caches costs the fast partitioner several times more (its few tens of numpy calls each
miss, and it streams the surface's rows from memory), while the reference's per-window interpreter loop costs
about the same either way: in a pipeline the ratio is smaller than the one printed here.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import click
import numpy as np

from microinspect.bench import FiniteFloatRange
from microinspect.geometry.camera import Intrinsics
from microinspect.planning.partition import (
    WindowSize,
    mask_coverage,
    partition_complete,
    partition_fast,
    partition_reference,
    window_size,
)
from microinspect.planning.synthetic import car_view, trunk_view


@dataclass(frozen=True)
class MaskBench:
    """Timings and results on one mask.

    Attributes:
        reference_ms, fast_ms, complete_ms: median wall time per call, milliseconds.
        fast_list_ms: median wall time of the fast partitioner plus making every Window (``list(...)``).
        speedup: reference_ms / fast_ms.
        windows: windows accepted by Algorithm 1 (both implementations).
        windows_complete: windows of the coverage-complete variant.
        identical: the fast windows equal the reference's, in order.
        coverage_paper, coverage_complete: share of mask pixels inside the windows of each variant.
        mask_pixels: pixels on the surface; shape: (height, width) of the mask.
    """

    reference_ms: float
    fast_ms: float
    fast_list_ms: float
    complete_ms: float
    speedup: float
    windows: int
    windows_complete: int
    identical: bool
    coverage_paper: float
    coverage_complete: float
    mask_pixels: int
    shape: tuple[int, int]


@dataclass(frozen=True)
class PartitionBenchResult:
    """The benchmark's result: one :class:`MaskBench` per mask name, and the configuration."""

    masks: dict[str, MaskBench]
    window: WindowSize
    overlap: float
    occupancy: float
    repeats: int
    min_time_s: float = 0.0

    def to_json(self) -> str:
        out = {name: asdict(m) for name, m in self.masks.items()}
        out["config"] = {"window": [self.window.width, self.window.height], "overlap": self.overlap,
                         "occupancy": self.occupancy, "repeats": self.repeats, "min_time_s": self.min_time_s}
        return json.dumps(out, sort_keys=False)


def _median_ms(fn: Callable[[], object], repeats: int, budget_s: float, min_s: float = 0.0) -> float:
    """Median wall time (ms) of ``fn`` over at least ``repeats`` calls and at least ``min_s`` seconds, stopping
    early after ``budget_s`` seconds (and five calls).

    The time floor is for fast functions: 50 calls of 0.05 ms last 2.5 ms, so one burst of another process on a
    shared machine would move their median; calls spread over ``min_s`` see the same bursts as the slow reference.
    """
    fn()  # warm-up: first-call costs (imports, caches) are not the partitioner's
    times = []
    start = time.perf_counter()
    while True:
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - start
        if (len(times) >= repeats and elapsed >= min_s) or (elapsed > budget_s and len(times) >= 5):
            break
    return float(np.median(times) * 1e3)


def bench_mask(
    mask: np.ndarray, size: WindowSize, overlap: float, occupancy: float, repeats: int, min_time_s: float = 0.0
) -> MaskBench:
    """Time the three partitioners on one mask (each over at least ``repeats`` calls and ``min_time_s`` seconds)
    and compare their windows."""
    ref = partition_reference(mask, size, overlap, occupancy)
    fast = partition_fast(mask, size, overlap, occupancy)
    comp = partition_complete(mask, size, overlap, occupancy)

    def median_ms(fn):
        return _median_ms(fn, repeats, 5.0, min_time_s)

    t_ref = median_ms(lambda: partition_reference(mask, size, overlap, occupancy))
    t_fast = median_ms(lambda: partition_fast(mask, size, overlap, occupancy))
    t_list = median_ms(lambda: list(partition_fast(mask, size, overlap, occupancy)))
    t_comp = median_ms(lambda: partition_complete(mask, size, overlap, occupancy))
    return MaskBench(
        reference_ms=round(t_ref, 4), fast_ms=round(t_fast, 4), fast_list_ms=round(t_list, 4),
        complete_ms=round(t_comp, 4),
        speedup=round(t_ref / t_fast, 2), windows=len(ref), windows_complete=len(comp), identical=ref == fast,
        coverage_paper=round(mask_coverage(mask, ref), 4), coverage_complete=round(mask_coverage(mask, comp), 4),
        mask_pixels=int(np.count_nonzero(mask)), shape=(int(mask.shape[0]), int(mask.shape[1])),
    )


def run_partition_bench(
    *, repeats: int = 50, overlap: float = 0.0, occupancy: float = 0.5, large: bool = False,
    min_time_s: float = 0.25,
) -> PartitionBenchResult:
    """Run the benchmark on the trunk and car masks (and the 2560x1920 car with ``large``); each timing spans at
    least ``repeats`` calls and ``min_time_s`` seconds."""
    K_nav = Intrinsics.from_hfov(640, 480, 120.0)
    K_ins = Intrinsics.from_hfov(1280, 720, 12.0)
    size = window_size(K_nav, K_ins)
    views = {"trunk": trunk_view(K_nav).mask, "car": car_view(K_nav).mask}
    if large:
        views["car_2560x1920"] = car_view(Intrinsics.from_hfov(2560, 1920, 120.0)).mask
    masks = {name: bench_mask(m, size, overlap, occupancy, repeats, min_time_s) for name, m in views.items()}
    return PartitionBenchResult(masks, size, overlap, occupancy, repeats, min_time_s)


def format_table(result: PartitionBenchResult) -> str:
    head = (f"partition benchmark: window {result.window.width}x{result.window.height} px, overlap "
            f"{result.overlap:g}, occupancy {result.occupancy:g}, median of at least {result.repeats} runs "
            f"and {result.min_time_s:g} s each")
    cols = f"{'mask':<14}{'size':>10}{'reference ms':>14}{'fast ms':>10}{'speedup':>9}{'fast+list ms':>14}" \
           f"{'windows':>9}{'identical':>11}{'cover paper':>13}{'complete ms':>13}{'windows':>9}{'cover compl':>13}"
    lines = [head, cols, "-" * len(cols)]
    for name, m in result.masks.items():
        lines.append(
            f"{name:<14}{m.shape[1]:>5}x{m.shape[0]:<4}{m.reference_ms:>14.3f}{m.fast_ms:>10.3f}{m.speedup:>8.1f}x"
            f"{m.fast_list_ms:>14.3f}"
            f"{m.windows:>9d}{('yes' if m.identical else 'NO'):>11}{m.coverage_paper:>13.4f}{m.complete_ms:>13.3f}"
            f"{m.windows_complete:>9d}{m.coverage_complete:>13.4f}"
        )
    return "\n".join(lines)


@click.command("partition")
@click.option("--repeats", default=50, show_default=True, type=click.IntRange(min=1), help="Timed runs per partitioner and mask (median).")
@click.option("--overlap", default=0.0, show_default=True, type=FiniteFloatRange(0.0, 1.0, max_open=True), help="Window overlap o in [0, 1).")
@click.option("--occupancy", default=0.5, show_default=True, type=FiniteFloatRange(0.0, 1.0, min_open=True), help="Occupancy threshold tau in (0, 1].")
@click.option("--large", is_flag=True, help="Also time a 2560x1920 car mask.")
@click.option("--min-time", "min_time_s", default=0.25, show_default=True, type=FiniteFloatRange(min=0.0, max=60.0),
              help="Least seconds each timing spans (more calls for the fast partitioners; medians).")
def cli(repeats: int, overlap: float, occupancy: float, large: bool, min_time_s: float):
    """Reference vs fast partitioner on the synthetic trunk and car masks (table + one JSON line)."""
    result = run_partition_bench(repeats=repeats, overlap=overlap, occupancy=occupancy, large=large,
                                 min_time_s=min_time_s)
    click.echo(format_table(result))
    click.echo(result.to_json())

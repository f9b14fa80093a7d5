"""The inspection as its users want it: a surface mosaic at inspection resolution with every finding located
on it, the resolution certified per capture and per surface cell, in one ``report.html`` per run folder.

>>> from microinspect.report import build_report   # build_report("runs/demo") writes runs/demo/report.html
"""

from microinspect.report.build import ReportResult, attach_report, build_report
from microinspect.report.compare import Comparison, compare_runs
from microinspect.report.folder import CaptureDoc, RunFolder, load_run_folder

__all__ = ["CaptureDoc", "Comparison", "ReportResult", "RunFolder", "attach_report", "build_report", "compare_runs",
           "load_run_folder"]

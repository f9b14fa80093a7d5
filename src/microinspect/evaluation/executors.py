"""Run a study's jobs: one simulated inspection per job, serially, in worker processes or on Ray.

A :class:`Job` is a small picklable description of one run; :func:`run_job` turns it into a
:class:`~microinspect.sim.session.RunSpec`, runs it and returns a :class:`~microinspect.evaluation.results.RunRow`
(a failing run becomes a row with ``error`` set, so it never stops the others). Every run is seeded by its job, so
the numbers do not depend on which executor ran it or in which order.

:func:`run_jobs` adds resume and progress: rows are appended to ``<study_dir>/rows.jsonl`` as they finish and a
rerun skips the keys already recorded without error (failed ones run again).

On Ray (a local instance, or a cluster at ``--address HOST:PORT``) a run does not write into the study folder: it
writes its traces and run folder in a temporary folder on the node that ran it and returns them, with its row, as
the task's return value (:func:`run_job_shipped`); the driver writes them under ``study_dir``. The study folder
therefore needs to exist only where the driver runs, as between machines. A task whose node dies (its raylet
killed, the machine lost) is retried on another node up to :data:`RAY_MAX_RETRIES` times: the run is seeded by
its job, so a retried run gives the row the first try would have.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from microinspect.errors import ConfigError, InputError, MissingDependencyError
from microinspect.evaluation.results import RunRow
from microinspect.interfaces.values import deg_or_none


def _deg(x) -> float | None:
    return deg_or_none(x, 5)

log = logging.getLogger("microinspect.evaluate")

__all__ = ["EXECUTORS", "RAY_MAX_RETRIES", "Job", "execute", "load_rows", "outcome_line", "run_job", "run_job_shipped",
           "run_jobs"]

EXECUTORS = ("serial", "process", "ray")
#: Times Ray runs a task again when the node or worker running it dies (a run's own errors are rows, not retried).
RAY_MAX_RETRIES = 3
RAY_CONNECT_TIMEOUT_S = 5.0  # how long to wait for the head's port to answer before saying no cluster is there (s)


@dataclass(frozen=True)
class Job:
    """One simulated run of a study.

    Attributes:
        study, scene, seed, gps_noise_m, feedback: what the run is (they make its key).
        disturbances: pushes as ``(force_N (3,), frame, start_s, duration_s)`` tuples (kept plain to pickle small).
        max_time_s: simulated seconds before the run stops.
        gimbal: "inproc" or "mavlink".
        calibration: a calibration file to fly with (None: the simulator's true model).
        sim: extra SimConfig fields (e.g. gimbal non-idealities).
        pipeline: overrides of the pipeline configuration (``feedback`` is set from ``feedback``).
        label: extra key part that tells runs with the same scene/sigma/feedback/seed apart (e.g. "push0.20s").
        study_dir: where the traces .npz go (``traces/<key>.npz``); None keeps none.
        run_folder: also write the full run folder (captures, overview) under ``runs/<key>``.
        params: free-form parameters copied into the row (e.g. the calibration label).
        run: further :class:`~microinspect.sim.session.RunSpec` fields (``zero_offset_deg``, ``ins_hfov_deg``,
            ``register_hfov_deg``, ``register_captures``).
    """

    study: str
    scene: str
    seed: int
    gps_noise_m: float = 0.0
    feedback: bool = True
    disturbances: tuple = ()
    max_time_s: float = 240.0
    gimbal: str = "inproc"
    calibration: str | None = None
    sim: dict = field(default_factory=dict, hash=False)
    pipeline: dict = field(default_factory=dict, hash=False)
    label: str = ""
    study_dir: str | None = None
    run_folder: bool = False
    params: dict = field(default_factory=dict, hash=False)
    run: dict = field(default_factory=dict, hash=False)

    @property
    def key(self) -> str:
        """Stable id, e.g. ``noise/car/s0.50/fb1/seed2`` (label inserted before the seed when set)."""
        parts = [self.study, self.scene, f"s{self.gps_noise_m:.2f}", f"fb{int(bool(self.feedback))}"]
        if self.label:
            parts.append(self.label)
        parts.append(f"seed{self.seed}")
        return "/".join(parts)

    @property
    def file_stem(self) -> str:
        return self.key.replace("/", "_")


def _spec(job: Job):
    from microinspect.interfaces.config import PipelineConfig
    from microinspect.sim.config import DisturbanceConfig
    from microinspect.sim.session import RunSpec

    cfg = PipelineConfig.model_validate({**job.pipeline, "feedback": bool(job.feedback)})
    model = None
    if job.calibration:
        from microinspect.io.calibration_file import load_calibration

        model = load_calibration(job.calibration)[0]
    pushes = tuple(DisturbanceConfig(force_N=tuple(f), frame=fr, start_s=s, duration_s=d)
                   for f, fr, s, d in job.disturbances)
    return RunSpec(scene=job.scene, gps_noise_m=float(job.gps_noise_m), seed=int(job.seed), disturbances=pushes,
                   pipeline=cfg, gimbal=job.gimbal, calibration=model, max_time_s=float(job.max_time_s),
                   sim=dict(job.sim), **{k: (tuple(v) if isinstance(v, list) else v) for k, v in job.run.items()})


def _row_params(job: Job) -> dict:
    p = {"max_time_s": job.max_time_s, "gimbal_link": job.gimbal,
         "disturbances": [list(map(_plain, d)) for d in job.disturbances], "label": job.label}
    if job.calibration:
        p["calibration"] = job.calibration
    if job.sim:
        p["sim"] = job.sim
    if job.pipeline:
        p["pipeline"] = job.pipeline
    if job.run:
        p["run"] = {k: _plain(v) for k, v in job.run.items()}
    p.update(job.params)
    return p


def _plain(x):
    return list(x) if isinstance(x, tuple) else x


def run_job(job: Job) -> RunRow:
    """Run one job and score it; any exception becomes ``RunRow.error`` (with the seed), never a raise."""
    wall0 = time.perf_counter()
    row = RunRow(key=job.key, study=job.study, scene=job.scene, seed=int(job.seed),
                 gps_noise_m=float(job.gps_noise_m), feedback=bool(job.feedback), params=_row_params(job),
                 summary=None, captures=[], traces_file=None, error=None, wall_s=0.0)
    try:
        from microinspect.sim.session import run_inspection

        spec = _spec(job)
        run_dir = None
        if job.run_folder and job.study_dir:
            run_dir = Path(job.study_dir) / "runs" / job.file_stem
            if run_dir.is_dir():  # the folder of an earlier, unfinished attempt at this run: never mix the two
                shutil.rmtree(run_dir)
        result = run_inspection(spec, run_dir)
        row.summary = result.summary
        row.captures = [
            {"task": int(rec.task), "stamp_s": float(rec.stamp_s), "est_error_deg": _deg(rec.est_error_rad),
             "true_error_deg": _deg(tr.true_error_rad), "sharp": bool(tr.sharp),
             "measured_error_deg": _deg(rec.measured_error_rad),
             "registered": None if rec.registration is None else bool(rec.registration.ok),
             "registration_error_px": _reg_error_px(rec, tr)}
            for rec, tr in zip(result.captures, result.truth)
        ]
        if job.study_dir:
            rel = Path("traces") / f"{job.file_stem}.npz"
            path = Path(job.study_dir) / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(path, **{k: np.asarray(v) for k, v in result.traces.items()})
            row.traces_file = rel.as_posix()
    except Exception as e:  # a failing run is a result, reported with its seed; the study goes on
        tb = traceback.format_exception(type(e), e, e.__traceback__)
        row.error = f"seed {job.seed}: {type(e).__name__}: {e}\n" + "".join(tb[-3:])
    row.wall_s = round(time.perf_counter() - wall0, 3)
    return row


def run_job_shipped(job: Job) -> tuple[RunRow, dict[str, bytes]]:
    """:func:`run_job` on a node that does not share the driver's disk: the job's files (traces, run folder) are
    written to a temporary folder here and returned as ``{path relative to the study folder: bytes}``, then the
    folder is removed. The row is the one :func:`run_job` gives (its ``traces_file`` is relative)."""
    if not job.study_dir:
        return run_job(job), {}
    local = Path(tempfile.mkdtemp(prefix="microinspect-job-"))
    try:
        row = run_job(dataclasses.replace(job, study_dir=str(local)))
        files = {p.relative_to(local).as_posix(): p.read_bytes() for p in sorted(local.rglob("*")) if p.is_file()}
    finally:
        shutil.rmtree(local, ignore_errors=True)
    return row, files


def _write_shipped(study_dir: str | None, files: dict[str, bytes]) -> None:
    """Write the files a remote run returned under ``study_dir`` (paths stay inside it)."""
    if not files:
        return
    if not study_dir:
        raise InputError("a remote run returned files but its job has no study_dir to write them to")
    root = Path(study_dir).resolve()
    for rel, data in files.items():
        path = (root / rel).resolve()
        if root not in path.parents:
            raise InputError(f"a remote run returned the file {rel!r}, outside its study folder {root}")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)


def _reg_error_px(rec, tr) -> float | None:
    """Distance (navigation px) between the registered footprint centre and the true one; None without either."""
    reg = rec.registration
    if reg is None or not reg.ok:
        return None
    d = float(np.linalg.norm(np.asarray(reg.measured_center_uv, float) - np.asarray(tr.true_center_uv, float)))
    return round(d, 5) if np.isfinite(d) else None



# --- executors ------------------------------------------------------------------------------------------------
def _serial(jobs: list[Job]) -> Iterator[RunRow]:
    for job in jobs:
        yield run_job(job)


def _die_with_parent(parent_pid: int) -> None:
    """Worker initializer: end this worker when the study's process ends, however it ends (a SIGKILL included).

    Linux delivers SIGTERM on the parent's death (prctl PR_SET_PDEATHSIG); elsewhere, and as a fallback, a daemon
    thread notices the parent is gone (the worker is re-parented) within a second.
    """
    import signal
    import threading

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:  # the parent died before the prctl took effect
        os._exit(1)

    def watch():
        while True:
            time.sleep(1.0)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def longest_first(jobs: list[Job]) -> list[Job]:
    """The jobs in the order a pool should start them: the likely longest first (most GPS noise, then the longest
    time limit; ties keep their order), so that no worker is left running a long job alone at the end while the
    others wait. Rows are keyed, so the order they finish in changes nothing in the study."""
    return sorted(jobs, key=lambda j: (-float(j.gps_noise_m), -float(j.max_time_s)))


def _process(jobs: list[Job], workers: int | None) -> Iterator[RunRow]:
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a forked child would inherit the parent's OpenGL/EGL context state (MuJoCo renderers), which is
    # not fork-safe; each spawned worker makes its own.
    n = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    pool = ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"), initializer=_die_with_parent,
                               initargs=(os.getpid(),))
    finished = False
    try:
        futures = {pool.submit(run_job, job): job for job in longest_first(jobs)}
        for fut in as_completed(futures):
            job = futures[fut]
            try:
                row = fut.result()
            except Exception as e:  # the worker itself died (run_job catches the run's own errors)
                row = RunRow(job.key, job.study, job.scene, int(job.seed), float(job.gps_noise_m),
                             bool(job.feedback), _row_params(job), None, [], None,
                             f"seed {job.seed}: worker failed: {type(e).__name__}: {e}", 0.0)
            yield row
        finished = True
    finally:
        if finished:
            pool.shutdown(wait=True)
        else:  # interrupted (Ctrl-C, SIGTERM, an error in the caller): no run outlives the study
            procs = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
                if p.is_alive():
                    p.kill()


def check_ray_address(address: str) -> None:
    """``--address`` is a Ray head's HOST:PORT (or ``auto``) and something answers there: Ray itself waits a minute
    or more for a head that is not there before it says so.

    Raises:
        ConfigError: not HOST:PORT, or nothing answers at it within ``RAY_CONNECT_TIMEOUT_S``.
    """
    if address == "auto":
        return
    host, sep, port = address.rpartition(":")
    if not (sep and host and port.isdigit()):
        raise ConfigError(f"--address: expected the Ray head's HOST:PORT (e.g. 127.0.0.1:6379), got {address!r}")
    import socket

    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ConfigError(
            f"no Ray cluster answers at {address} ({e.strerror or type(e).__name__}); start its head with "
            "'ray start --head --port=PORT' (and --node-ip-address where other machines must reach it), then "
            "pass the head's HOST:PORT") from None


def _ray_init(ray, address: str | None, workers: int | None) -> None:
    if ray.is_initialized():
        return
    if not address:
        ray.init(ignore_reinit_error=True, log_to_driver=False, num_cpus=workers or os.cpu_count())
        return
    check_ray_address(address)
    try:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    except Exception as e:  # Ray raises ConnectionError, RuntimeError or its own auth errors
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ConfigError(
            f"could not join the Ray cluster at {address} ({type(e).__name__}: {first}); start its head with "
            "'ray start --head --port=PORT', give this driver the cluster's RAY_AUTH_TOKEN, and pass the head's "
            "HOST:PORT") from None


def _ray(jobs: list[Job], address: str | None, workers: int | None) -> Iterator[RunRow]:
    try:
        import ray
    except ImportError:
        raise MissingDependencyError("ray", "ray", "the Ray executor") from None
    _ray_init(ray, address, workers)
    # A node that dies takes its tasks with it: Ray runs them again elsewhere (max_retries). A run's own
    # exception is already a row (run_job), so exceptions are not retried.
    remote = ray.remote(num_cpus=1, max_retries=RAY_MAX_RETRIES, retry_exceptions=False)(run_job_shipped)
    refs = {remote.remote(job): job for job in jobs}
    pending = list(refs)
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        job = refs[done[0]]
        try:
            row, files = ray.get(done[0])
            _write_shipped(job.study_dir, files)
            yield row
        except Exception as e:
            yield RunRow(job.key, job.study, job.scene, int(job.seed), float(job.gps_noise_m),
                         bool(job.feedback), _row_params(job), None, [], None,
                         f"seed {job.seed}: ray task failed: {type(e).__name__}: {e}", 0.0)


def execute(jobs: Iterable[Job], executor: str = "serial", *, workers: int | None = None,
            address: str | None = None) -> Iterator[RunRow]:
    """Run jobs and yield their rows as they finish (completion order, not job order)."""
    jobs = list(jobs)
    if executor not in EXECUTORS:
        raise ConfigError(f"executor: expected one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None and workers < 1:
        raise InputError(f"workers must be >= 1, got {workers}")
    if not jobs:
        return iter(())
    if executor == "serial":
        return _serial(jobs)
    if executor == "process":
        return _process(jobs, workers)
    return _ray(jobs, address, workers)


# --- resume and progress --------------------------------------------------------------------------------------
def load_rows(path) -> dict[str, RunRow]:
    """The rows recorded in a rows.jsonl, latest per key (a truncated last line from a killed run is skipped)."""
    path = Path(path)
    rows: dict[str, RunRow] = {}
    if not path.exists():
        return rows
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = RunRow.from_dict(json.loads(line))
        except (ValueError, KeyError, TypeError):
            log.warning("%s:%d: unreadable row skipped", path, n)
            continue
        rows[row.key] = row
    return rows


def changed_params(row: RunRow, job: Job) -> str:
    """How the options a recorded row was run with differ from the job's ('' when they do not), e.g.
    ``max_time_s 240.0 -> 10.0``."""
    want = json.loads(json.dumps(_row_params(job), default=str))
    have = json.loads(json.dumps(row.params, default=str))
    # an option the row does not record (a row written by hand or by an older version) is not held against it
    diffs = [f"{k} {have[k]!r} -> {v!r}" for k, v in want.items() if k in have and have[k] != v]
    return ", ".join(diffs)


def outcome_line(row: RunRow) -> str:
    """One line per finished run for the progress log."""
    if row.error:
        return f"FAIL {row.key}: {row.error.splitlines()[0]}"
    s = row.summary or {}

    def pct(x):
        return "-" if x is None else f"{100 * x:.1f}%"

    return (f"ok   {row.key}: captured {pct(s.get('captured_coverage'))}, footprint "
            f"{pct(s.get('footprint_coverage'))}, captures {s.get('captures')}, collisions {s.get('collisions')}"
            f" ({row.wall_s:.1f} s)")


def run_jobs(jobs: Iterable[Job], study_dir, executor: str = "serial", *, workers: int | None = None,
             address: str | None = None, progress: bool = True,
             on_row: Callable[[RunRow], None] | None = None) -> list[RunRow]:
    """Run the jobs not yet recorded in ``study_dir/rows.jsonl`` and return all rows in job order.

    Finished rows are appended to rows.jsonl as they come in, so an interrupted study resumes where it stopped;
    keys recorded with an error run again.
    """
    jobs = list(jobs)
    keys = [j.key for j in jobs]
    if len(set(keys)) != len(keys):
        raise InputError("jobs: two jobs share a key; give them distinct labels")
    study_dir = Path(study_dir)
    study_dir.mkdir(parents=True, exist_ok=True)
    rows_path = study_dir / "rows.jsonl"
    done = {k: r for k, r in load_rows(rows_path).items() if r.error is None}
    by_key = {j.key: j for j in jobs}
    changed = {k: diff for k in list(done) if k in by_key and (diff := changed_params(done[k], by_key[k]))}
    if changed:  # recorded with other options: those rows are not this study's; run them again
        first = next(iter(changed.values()))
        log.warning("%s: %d recorded run(s) used other options (%s); running them again with the new ones",
                    study_dir.name, len(changed), first)
        for k in changed:
            del done[k]
    todo = [j for j in jobs if j.key not in done]
    if len(todo) < len(jobs):
        log.info("%s: %d of %d runs already recorded, %d to run", study_dir.name, len(jobs) - len(todo), len(jobs),
                 len(todo))
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="run", desc=study_dir.name, smoothing=0.1)
    try:
        with rows_path.open("a") as f:
            for row in execute(todo, executor, workers=workers, address=address):
                f.write(json.dumps(row.to_dict()) + "\n")
                f.flush()
                done[row.key] = row
                if bar is not None:
                    bar.write(outcome_line(row))
                    bar.update(1)
                else:
                    log.info("%s", outcome_line(row))
                if on_row is not None:
                    on_row(row)
    finally:
        if bar is not None:
            bar.close()
    return [done[k] for k in keys if k in done]

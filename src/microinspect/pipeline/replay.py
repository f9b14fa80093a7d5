"""Run the pipeline offline over a recorded bag (``microinspect run --replay``).

A bag written by ``run --record bag`` (:class:`microinspect.sim.recording.BagRunRecorder`) or by ``fly`` carries in
its ``metadata.yaml`` what a replay needs to rebuild the same pipeline: the configuration, the calibration the run
flew with and a simulated scene's record (:data:`microinspect.io.topics.META_CONFIG` and the others).

Replay (:func:`replay_bag`) builds the segmentor, tracker and detector from the configuration, the kinematic model
from the calibration with the recorded camera_info, a :class:`~microinspect.io.replay_link.ReplayGimbalLink` and a
:class:`~microinspect.pipeline.sweep.SweepExecutor` over the bag's navigation frames; a capture is the recorded
inspection image nearest the frame. No simulator is involved, so the summary has no ground-truth scores; it has
the paper's estimated pointing error (from the estimated footprint) instead.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from types import SimpleNamespace

from microinspect.errors import ConfigError, InputError
from microinspect.geometry.kinematics import KinematicModel
from microinspect.interfaces import registry
from microinspect.interfaces.config import PipelineConfig
from microinspect.io.topics import META_CALIBRATION, META_CONFIG, META_SCENE
from microinspect.perception.presets import tuned_for_scene
from microinspect.pipeline.record import RunRecord
from microinspect.pipeline.run import run
from microinspect.pipeline.sweep import build_executor

log = logging.getLogger("microinspect.replay")




def bag_metadata(path) -> dict[str, str]:
    """The ``custom_data`` of a rosbag2's ``metadata.yaml`` ({} when there is none); a bag of another topic schema
    is refused (:func:`microinspect.io.bag_reader.bag_custom_data`)."""
    from microinspect.io.bag_reader import bag_custom_data

    return bag_custom_data(path)


def recorded_config(path) -> PipelineConfig | None:
    """The pipeline configuration a bag was recorded with (None for a bag that does not carry one)."""
    return _config_of(bag_metadata(path), path)


def _config_of(meta: dict, bag) -> PipelineConfig | None:
    """The recorded configuration in ``meta``; one that does not load in this version (a bag from another
    version, its metadata edited) is refused in one line that says how to replay it all the same."""
    from pydantic import ValidationError

    text = meta.get(META_CONFIG)
    if text is None:
        return None
    try:
        return PipelineConfig.model_validate_json(text)
    except ValidationError as e:
        first = next((x for x in e.errors() if x["type"] == "extra_forbidden"), e.errors()[0])
        where = ".".join(str(x) for x in first["loc"]) or "(root)"
        raise ConfigError(f"bag {bag}: the pipeline configuration it was recorded with does not load in this "
                          f"version ({where}: {first['msg']}); replay it with --config FILE (the defaults: "
                          "microinspect.io.config.dump_config())") from None



def replay_bag(bag, out_dir=None, *, config: PipelineConfig | None = None, model: KinematicModel | None = None,
               source_options: dict | None = None, on_written=None, prepare=None, stop=None) -> dict:
    """Run the pipeline over a recorded bag, without the simulator, and summarise it.

    Args:
        bag: the rosbag2 directory (or its .mcap file).
        out_dir: the run folder to write (captures/, events.jsonl, overview.png, summary.json); None writes nothing.
        config: the pipeline configuration; None uses the one the bag was recorded with, else the defaults.
        model: the kinematic model (its intrinsics are replaced by the bag's camera_info); None uses the
            calibration recorded in the bag.
        source_options: keyword arguments for :class:`~microinspect.io.bag_reader.BagSource` (a drone's topic names).
        on_written: called with the run folder once it is written (``microinspect run --replay`` builds the
            report there).
        prepare: called once what the bag records has been read and checked, before ``out_dir`` is first
            written: a CLI makes or empties its folder there.
        stop: polled before every frame (a :class:`~microinspect.io.run_folder.GracefulStop`): once it is true the
            replay ends there with its folder complete, ``"finished": false`` and ``"interrupted"`` the signal's
            name in the summary.

    Returns:
        The summary: captures, windows planned/failed, revisits, partitions, sweeps, track losses, detections on
        the captures, the estimated pointing error (mean/max, degrees), event counts, and how the captures compare
        with those recorded in the bag (``recorded_captures``, ``same_captures_as_recorded``: same windows at the same stamps).

    Raises:
        InputError: not a bag, or one the pipeline cannot run on (no navigation depth, no gimbal attitude).
        ConfigError: no calibration given and none recorded in the bag.
    """
    from microinspect.io.bag_reader import BagSource

    meta = bag_metadata(bag)
    if config is None:
        config = _config_of(meta, bag) or PipelineConfig()
    if model is None:
        if META_CALIBRATION not in meta:
            raise ConfigError(f"bag {bag} carries no calibration: pass one (--calibration FILE, or calibration: in "
                              "the config)")
        try:
            model = KinematicModel.from_dict(json.loads(meta[META_CALIBRATION]))
        except (InputError, ValueError, KeyError, TypeError) as e:
            raise ConfigError(f"bag {bag}: the calibration it was recorded with does not load ({e}); replay it "
                              "with --calibration FILE") from None
    scene = None
    if META_SCENE in meta:
        try:
            s = json.loads(meta[META_SCENE])
            scene = SimpleNamespace(name=s["name"], hsv_range=tuple(tuple(x) for x in s["hsv_range"]),
                                    depth_range_m=tuple(s["depth_range_m"]), smallest_target=s.get("smallest_target"))
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(f"bag {bag}: the simulated scene's record in its metadata does not load "
                             f"({type(e).__name__}: {e}); use a recording made by this version") from None
    config = tuned_for_scene(config, scene)
    header = {"source": str(bag), "scene": None if scene is None else scene.name,
              "smallest_target": None if scene is None else scene.smallest_target,
              "feedback": config.feedback, "components": registry.components_summary(config)}
    src = BagSource(bag, **(source_options or {}))  # a bag that does not open is refused before out_dir is touched
    try:
        if prepare is not None:
            prepare()
        folder = RunRecord(out_dir, header=header)
    except BaseException:
        src.close()
        raise
    try:
        with src:
            infos = src.camera_info()
            if infos.nav is not None and infos.ins is not None:
                model = dataclasses.replace(model, K_nav=infos.nav, K_ins=infos.ins)
            segmentor, tracker, detector = registry.make_components(config)
            ex = build_executor(model, config, segmentor, tracker, src.replay_link(), src.capture_inspection,
                               detector)
            run(src, ex, [folder], stop=stop)
            recorded = [(c.value["task"], round(float(c.value["stamp_s"]), 6)) for c in src.captures()]
            unpaired = src.unpaired_images
        replayed = [(c.task, round(c.stamp_s, 6)) for c in ex.captures]
        summary = folder.summary(extra={"frames": folder.frames, "unpaired_images": unpaired,
                                        "recorded_captures": len(recorded),
                                        "same_captures_as_recorded": bool(recorded) and replayed == recorded})
        interrupted = stop is not None and stop()
        # as a simulated run's summary has it: null unless stopped
        summary.extra["interrupted"] = (getattr(stop, "signal_name", None) or "stopped") if interrupted else None
        if interrupted:
            summary.finished = False
        doc = summary.to_json()
        folder.finish(doc, model=model, method="recorded", on_written=[on_written] if on_written else [])
    finally:
        folder.close()
    return doc



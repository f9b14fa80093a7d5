"""The run-folder report: mosaic placement, findings, resolution, and report.html rendered in headless Chromium."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from microinspect.errors import InputError
from microinspect.report import build_report, load_run_folder
from microinspect.report.mosaic import layout_mosaic
from microinspect.report.synthetic import write_synthetic_run


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_synthetic_run(tmp_path_factory.mktemp("run"), np.random.default_rng(3))


@pytest.fixture(scope="module")
def built(synthetic):
    return build_report(synthetic.path, target_mm=12.0)


def test_mosaic_places_every_capture_where_it_truly_looks(synthetic):
    layout = layout_mosaic(load_run_folder(synthetic.path))
    assert len(layout.placed) == 6
    err_nav = np.linalg.norm(layout.mosaic_to_nav(layout.centers_M()) - synthetic.centers_uv, axis=1)
    assert np.max(err_nav * layout.scale) < 0.5  # inspection pixels
    assert sum(p.tied > 0 for p in layout.placed) >= 4  # the horizontal neighbours matched
    assert [p.refused for p in layout.placed].count(True) == 1


def test_findings_deduplicated_located_and_sized(synthetic, built):
    doc = json.loads((built.folder / "report.json").read_text())
    assert built.detections == 2 * len(synthetic.targets_N_m)  # every target seen by two captures
    assert built.findings == len(synthetic.targets_N_m)
    for f in doc["findings"]:
        err_mm = 1000 * np.min(np.linalg.norm(synthetic.targets_N_m - np.array(f["p_N_m"]), axis=1))
        assert err_mm < 1.0
        assert f["size_mm"] == pytest.approx(synthetic.target_mm, rel=0.1)
        assert f["views"] == 2
        assert (synthetic.path / f["crop"]).is_file()


def test_resolution_budget_and_coverage(synthetic, built):
    doc = json.loads((built.folder / "report.json").read_text())
    r = doc["resolution"]
    assert r["budget_mm"] == pytest.approx(2.0)  # 6 px across 12 mm
    # About 3 m range, 320 px over 12 deg: f = 160 / tan(6 deg) px, GSD = range / f, over cos(incidence).
    f = 160 / np.tan(np.radians(6.0))
    for c in doc["captures"]:
        assert c["gsd_normal_mm"] == pytest.approx(1000 * c["range_m"] / f, rel=1e-6)
        assert c["gsd_mm"] == pytest.approx(c["gsd_normal_mm"] / np.cos(np.radians(c["incidence_deg"])), rel=1e-6)
        assert 2.9 < c["range_m"] < 3.6
    worst = max(c["gsd_mm"] for c in doc["captures"])
    loose = build_report(synthetic.path, target_mm=6 * worst * 1.01)  # every capture within the budget
    assert loose.coverage_at_resolution > 0.95
    assert json.loads((loose.folder / "report.json").read_text())["resolution"]["advice"] is None
    tight = build_report(synthetic.path, target_mm=1.5)  # 0.25 mm/px: a 2 mm/px camera certifies nothing
    assert tight.coverage_at_resolution == 0.0
    # ...and says how close it would have to fly: the range at which the coarsest capture meets 0.25 mm/px.
    t = json.loads((tight.folder / "report.json").read_text())["resolution"]
    need = min(c["range_m"] * 0.25 / c["gsd_mm"] for c in doc["captures"])
    assert t["range_for_budget_m"] == pytest.approx(need, rel=1e-6) and 0.3 < need < 0.5
    assert t["over_budget"] == len(doc["captures"]) and f"fly at <= {need:.2f} m" in t["advice"]
    assert f"fly at &lt;= {need:.2f} m" in tight.html.read_text()  # the page says it too
    build_report(synthetic.path, target_mm=12.0)


def test_old_run_folder_refused_with_its_version(tmp_path):
    run = write_synthetic_run(tmp_path / "old", np.random.default_rng(1), rows=1, cols=2)
    s = json.loads((run.path / "summary.json").read_text())
    s["microinspect_version"] = "0.0.3"
    (run.path / "summary.json").write_text(json.dumps(s))
    with pytest.raises(InputError, match="microinspect 0.0.3"):
        build_report(run.path)
    assert not (run.path / "report.html").exists()


def test_not_a_run_folder(tmp_path):
    with pytest.raises(InputError, match="run folder not found"):
        build_report(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no calibration.yaml"):
        build_report(tmp_path / "empty")


CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--no-first-run", "--enable-logging=stderr", "--v=0",
                  "--virtual-time-budget=10000"]


def test_report_html_renders_in_headless_chromium(synthetic, built, tmp_path):
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium not found: install it (Debian: apt-get install chromium; 'make install' does)")
    html = built.html.read_text()
    assert not re.search(r"\bfetch\(|XMLHttpRequest|https?://", html)  # self-contained, offline
    proc = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom",
                           built.html.as_uri()], capture_output=True, text=True, timeout=90, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", proc.stdout)
    assert body, proc.stdout[:500]
    attrs = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body.group(1)))
    assert int(attrs["tiles-requested"]) >= 1
    assert attrs["tiles-loaded"] == attrs["tiles-requested"]
    assert attrs["tiles-failed"] == "0"
    assert attrs["js-errors"] == "0"
    console = [ln for ln in proc.stderr.splitlines() if "CONSOLE" in ln]
    assert not [ln for ln in console if re.search(r"error|uncaught", ln, re.IGNORECASE)], console
    assert proc.stdout.count('class="mark"') == built.findings  # every finding drawn over the mosaic


def test_compare_two_days_new_gone_persisting_and_a_different_surface_refused(tmp_path):
    from microinspect.report.compare import compare_runs

    a = write_synthetic_run(tmp_path / "day0", np.random.default_rng(5), rows=2, cols=4)
    T = a.targets_N_m
    # Day 1, framed 6 x 3 nav px differently: target 0 moved 2 mm (persists), target 1 gone, one new 5 cm off.
    day1 = np.vstack([T[0] + [0.002, 0.0, 0.0], T[2:], T[1] + [0.0, 0.05, 0.0]])
    b = write_synthetic_run(tmp_path / "day1", np.random.default_rng(5), rows=2, cols=4, offset_uv=(6.0, 3.0),
                            targets_N_m=day1)
    c = compare_runs(a.path, b.path, tmp_path / "cmp")
    assert (len(c.persisting), len(c.gone), len(c.new)) == (len(T) - 1, 1, 1)
    assert max(d for _, _, d in c.persisting) == pytest.approx(2.0, abs=0.5)  # the moved one, in mm
    assert c.score > 0.9
    doc = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert doc["persisting"] == len(T) - 1 and all((tmp_path / "cmp" / "crops").iterdir())
    other = write_synthetic_run(tmp_path / "other", np.random.default_rng(99), rows=2, cols=4)
    with pytest.raises(InputError, match="alignment score"):
        compare_runs(a.path, other.path, tmp_path / "cmp2")
    assert not (tmp_path / "cmp2").exists()


def test_compare_builds_again_a_report_an_older_microinspect_built(tmp_path):
    """A report.json of an older format (no "format": the findings before detections off the surface were
    listed apart) is not read as it is: compare builds the report again; a damaged one too. The current one is
    read as it is."""
    from microinspect.report.build import REPORT_FORMAT
    from microinspect.report.compare import _load

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=2, cols=2)
    path = build_report(run.path).folder / "report.json"
    doc = json.loads(path.read_text())
    assert doc["format"] == REPORT_FORMAT and _load(run.path)[1] == doc
    old = dict(doc, findings=doc["findings"] + [dict(doc["findings"][0], id="F999")])
    del old["format"]
    path.write_text(json.dumps(old))
    again = _load(run.path)[1]
    assert again["format"] == REPORT_FORMAT and len(again["findings"]) == len(doc["findings"])
    path.write_text("{ cut")
    assert _load(run.path)[1]["format"] == REPORT_FORMAT


def _row_with_capture_2_off(tmp_path):
    """Four captures in a row; capture 2's registration off by (0.6, -0.4) navigation px (about 6 inspection px
    at this scale)."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(4), rows=1, cols=4, refused=())
    p = sorted((run.path / "captures").glob("0002_*.json"))[0]
    doc = json.loads(p.read_text())
    doc["registration"]["measured_center_uv"] = (np.array(doc["registration"]["measured_center_uv"])
                                                 + [0.6, -0.4]).tolist()
    p.write_text(json.dumps(doc))
    return run


def test_refinement_closes_a_seam_the_registration_left(tmp_path):
    run = _row_with_capture_2_off(tmp_path)
    folder = load_run_folder(run.path)

    def seams(layout):
        c = layout.mosaic_to_nav(layout.centers_M()) * layout.scale
        t = run.centers_uv * layout.scale
        return [float(np.linalg.norm((c[j] - c[i]) - (t[j] - t[i]))) for i, j in ((1, 2), (2, 3))]

    before = seams(layout_mosaic(folder, refine=False))
    after = layout_mosaic(folder)
    assert min(before) > 5.0
    assert max(seams(after)) < 1.0  # one block per narrow overlap: the prior keeps a little of the error
    assert all(p.tied for p in after.placed)


def test_a_writer_never_fails_for_its_report(tmp_path, caplog):
    from microinspect.report import attach_report

    (tmp_path / "run").mkdir()
    assert attach_report(tmp_path / "run") is None  # no calibration.yaml: logged, not raised
    assert "report.html not written" in caplog.text and "calibration.yaml" in caplog.text


def test_a_quantised_border_places_a_capture_within_its_tolerance_only(tmp_path):
    """Every capture registered on a straight border 0.3 nav px off across it, within the border's 0.5 px
    quantisation: the placement keeps the prediction (the measurement cannot tell them apart); 0.7 px off, the
    capture moves by the 0.2 px beyond the tolerance."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=1, cols=3, refused=())
    paths = sorted((run.path / "captures").glob("*.json"))

    def offset_all(dv: float, tolerance) -> np.ndarray:
        for p in paths:
            doc = json.loads(p.read_text())
            reg = doc["registration"]
            reg["measured_center_uv"] = (np.array(reg["predicted_center_uv"]) + [0.0, dv]).tolist()
            reg.update(residual_px=[0.0, dv], mode="border", direction_uv=[0.0, 1.0], tolerance_px=tolerance)
            p.write_text(json.dumps(doc))
        layout = layout_mosaic(load_run_folder(run.path), refine=False)
        return layout.mosaic_to_nav(layout.centers_M()) - run.centers_uv

    assert np.abs(offset_all(0.3, 0.5)).max() < 0.01
    assert np.allclose(offset_all(0.3, None)[:, 1], 0.3, atol=0.01)  # a plain measurement is taken as it is
    assert np.allclose(offset_all(0.7, 0.5)[:, 1], 0.2, atol=0.01)


def test_a_texture_match_whose_halves_disagree_places_a_capture_within_its_spread_only(tmp_path):
    """Every capture's texture match 0.3 nav px off the prediction with its template's halves 0.4 px apart
    (``spread_px``: the car's paint, drawn without anti-aliasing): the placement keeps the prediction, and its
    prior is as wide as the spread; 0.6 px off, the capture moves by the 0.2 px beyond it. A run folder written
    before the spread was recorded reads as before (a plain measurement)."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=1, cols=3, refused=())
    paths = sorted((run.path / "captures").glob("*.json"))

    def offset_all(dv: float, spread) -> np.ndarray:
        for p in paths:
            doc = json.loads(p.read_text())
            reg = doc["registration"]
            reg["measured_center_uv"] = (np.array(reg["predicted_center_uv"]) + [0.0, dv]).tolist()
            reg.update(residual_px=[0.0, dv], mode="texture", spread_px=spread)
            if spread is None:
                del reg["spread_px"]
            p.write_text(json.dumps(doc))
        folder = load_run_folder(run.path)
        assert all(c.spread_px == (spread or 0.0) and c.tolerance_px == 0.0 for c in folder.captures)
        layout = layout_mosaic(folder, refine=False)
        return layout.mosaic_to_nav(layout.centers_M()) - run.centers_uv

    assert np.abs(offset_all(0.3, 0.4)).max() < 0.01
    assert np.allclose(offset_all(0.3, None)[:, 1], 0.3, atol=0.01)
    assert np.allclose(offset_all(0.6, 0.4)[:, 1], 0.2, atol=0.01)


def test_the_mosaic_places_captures_with_the_rigs_offset_fitted_over_the_intervals(tmp_path):
    """The online filter took each texture match as a point and, from the second capture on, pointed with a
    0.06 deg pan offset it had read from the matches' errors (the truth: none). Every match is 0.1 px off the
    truth with its halves 0.3 px apart. The mosaic fits the offset again over all the matches taken as
    intervals, from the offset the run started with: every capture lands on the truth, not on the online
    prediction (0.2 px off) nor on the matches."""
    from microinspect.gimbal.correction import corrected_rotation
    from microinspect.interfaces.values import ZeroOffset
    from microinspect.pipeline.bias_model import predicted_center_uv
    from microinspect.report.mosaic import rig_offset_captures

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=1, cols=3, refused=())
    model = load_run_folder(run.path).model
    bogus = ZeroOffset.from_deg(0.06, 0.0)
    for k, p in enumerate(sorted((run.path / "captures").glob("*.json"))):
        doc = json.loads(p.read_text())
        R = np.array(doc["reported_G_R_Gt"])
        off = ZeroOffset() if k == 0 else bogus
        doc["zero_offset_deg"] = {"pan_deg": off.pan_deg, "tilt_deg": off.tilt_deg}
        pred = predicted_center_uv(model, corrected_rotation(R, off), doc["depth_I_m"])
        meas = np.array(doc["true_center_uv"]) + [0.0, 0.1]
        doc["registration"].update(predicted_center_uv=pred.tolist(), measured_center_uv=meas.tolist(),
                                   residual_px=(meas - pred).tolist(), mode="texture", spread_px=0.3)
        p.write_text(json.dumps(doc))
    folder = load_run_folder(run.path)
    online = np.array([c.predicted_center_uv for c in folder.captures]) - run.centers_uv
    assert np.linalg.norm(online[1:], axis=1).min() > 0.15
    caps = rig_offset_captures(folder, list(folder.captures))
    assert np.abs(np.array([c.predicted_center_uv for c in caps]) - run.centers_uv).max() < 0.01
    layout = layout_mosaic(folder, refine=False)
    assert np.abs(layout.mosaic_to_nav(layout.centers_M()) - run.centers_uv).max() < 0.01
    # A folder from before the spread was recorded: the matches are points, the captures stay as flown.
    for p in sorted((run.path / "captures").glob("*.json")):
        doc = json.loads(p.read_text())
        del doc["registration"]["spread_px"]
        p.write_text(json.dumps(doc))
    old = load_run_folder(run.path)
    assert [c.predicted_center_uv.tolist() for c in rig_offset_captures(old, list(old.captures))] == [
        c.predicted_center_uv.tolist() for c in old.captures]


def test_a_match_whose_halves_could_not_be_registered_is_left_out_of_the_rigs_fit(tmp_path):
    """As above, four captures, and the last match's halves could not be registered (``spread_px`` null: no
    interval) with the match 0.5 px off: the fit runs over the three intervals and leaves that one out, so every
    capture's prediction lands on the truth (the online one is 0.2 px off); the match, of unknown accuracy, no
    longer places its own capture either: the model does."""
    from microinspect.gimbal.correction import corrected_rotation
    from microinspect.interfaces.values import ZeroOffset
    from microinspect.pipeline.bias_model import predicted_center_uv
    from microinspect.report.mosaic import rig_offset_captures

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(5), rows=1, cols=4, refused=())
    model = load_run_folder(run.path).model
    bogus = ZeroOffset.from_deg(0.06, 0.0)
    paths = sorted((run.path / "captures").glob("*.json"))
    for k, p in enumerate(paths):
        doc = json.loads(p.read_text())
        R = np.array(doc["reported_G_R_Gt"])
        off = ZeroOffset() if k == 0 else bogus
        doc["zero_offset_deg"] = {"pan_deg": off.pan_deg, "tilt_deg": off.tilt_deg}
        pred = predicted_center_uv(model, corrected_rotation(R, off), doc["depth_I_m"])
        last = k == len(paths) - 1
        meas = np.array(doc["true_center_uv"]) + [0.0, 0.5 if last else 0.1]
        doc["registration"].update(predicted_center_uv=pred.tolist(), measured_center_uv=meas.tolist(),
                                   residual_px=(meas - pred).tolist(), mode="texture",
                                   spread_px=None if last else 0.3)
        p.write_text(json.dumps(doc))
    folder = load_run_folder(run.path)
    assert folder.captures[-1].interval_px == 0.0 and all(c.interval_px == 0.3 for c in folder.captures[:-1])
    online = np.array([c.predicted_center_uv for c in folder.captures]) - run.centers_uv
    assert np.linalg.norm(online[1:], axis=1).min() > 0.15
    caps = rig_offset_captures(folder, list(folder.captures))
    assert np.abs(np.array([c.predicted_center_uv for c in caps]) - run.centers_uv).max() < 0.01
    err = layout_mosaic(folder, refine=False)
    err = err.mosaic_to_nav(err.centers_M()) - run.centers_uv
    assert np.abs(err).max() < 0.01


def test_a_tracker_drift_is_anchored_on_the_partition_frame(tmp_path):
    """Every capture's tracked centre 0.2 nav px off (a tracker's slow drift, the same for all): the pairs see
    nothing, the placement keeps it; registered once more against the partition frame in plan/, each capture is
    placed on P itself."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(6), rows=2, cols=3, refused=(), plan=True)
    for p in sorted((run.path / "captures").glob("*.json")):
        doc = json.loads(p.read_text())
        doc["center_uv"] = (np.array(doc["center_uv"]) + [0.0, 0.2]).tolist()
        p.write_text(json.dumps(doc))
    folder = load_run_folder(run.path)

    def err(layout):
        return np.linalg.norm(layout.mosaic_to_nav(layout.centers_M()) - run.centers_uv, axis=1)

    assert np.all(np.abs(err(layout_mosaic(folder, refine=False)) - 0.2) < 0.01)
    anchored = layout_mosaic(folder)
    assert all(p.anchor_nav is not None for p in anchored.placed)
    assert err(anchored).max() < 0.05
    shutil.rmtree(run.path / "plan")  # no partition frame kept: the drift stays
    assert err(layout_mosaic(load_run_folder(run.path))).min() > 0.15


class _ArrayMosaic:
    """A mosaic stand-in for compare's image look-ups: ``region`` of an in-memory grey image."""

    def __init__(self, img):
        self.img = img

    def region(self, x0, y0, x1, y1):
        out = np.full((y1 - y0, x1 - x0), 38, np.uint8)
        h, w = self.img.shape
        ax0, ay0, ax1, ay1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
        out[ay0 - y0:ay1 - y0, ax0 - x0:ax1 - x0] = self.img[ay0:ay1, ax0:ax1]
        return out


def test_an_object_gone_from_a_patterned_background_is_not_unchanged():
    """A small blob on a strong grid: without it the grid still correlates above SAME_NCC, but its core differs
    far more than its surroundings, so the look again calls it changed; the same image twice is unchanged."""
    from microinspect.report import compare as C

    yy, xx = np.mgrid[0:200, 0:200]
    rng = np.random.default_rng(0)
    grid = 120 + 70 * ((xx % 12 < 3) | (yy % 12 < 3)) + rng.normal(0, 2, (200, 200))
    blob = np.hypot(xx - 100.5, yy - 100.5) <= 2.5
    with_blob = np.clip(np.where(blob, 60, grid), 0, 255).astype(np.uint8)
    without = np.clip(grid + rng.normal(0, 2, (200, 200)), 0, 255).astype(np.uint8)
    a, b = _ArrayMosaic(with_blob), _ArrayMosaic(without)
    r, covered, q, *_ = C.look_again(a, b, (100.5, 100.5), np.eye(3), size_mm=1.2, gsd_mm=0.25)
    assert covered == 1.0 and r >= C.SAME_NCC  # the old test alone: unchanged
    assert q > C.CORE_RATIO_MAX and not C._unchanged(r, q)
    r2, _, q2, *_ = C.look_again(a, _ArrayMosaic(with_blob), (100.5, 100.5), np.eye(3), size_mm=1.2, gsd_mm=0.25)
    assert C._unchanged(r2, q2)


def test_two_flights_of_a_curved_surface_are_carried_through_their_relative_pose():
    """Findings on a cylinder (a car's side, curving away at its ends) seen from two poses 0.45 m and 6 deg
    apart: a homography that holds the middle leaves the ends centimetres out; the relative pose fitted
    to the findings puts every B finding onto its A partner within a millimetre."""
    import cv2

    from microinspect.report import compare as C

    ang = np.linspace(-0.9, 0.9, 14)
    P = np.c_[1.6 * np.sin(ang), np.linspace(-0.2, 0.2, 14), 3.0 + 1.6 * (1 - np.cos(ang))]  # in A's N, metres
    c, s = np.cos(np.radians(6)), np.sin(np.radians(6))
    R_ab = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # B's N -> A's N
    t_ab = np.array([0.45, 0.05, 0.1])
    Pb = (P - t_ab) @ R_ab  # the same points in B's N
    cam, scale = np.array([500.0, 320.0, 500.0, 240.0]), 20.0

    def doc(Q):
        uv = np.c_[cam[0] * Q[:, 0] / Q[:, 2] + cam[1], cam[2] * Q[:, 1] / Q[:, 2] + cam[3]]
        fs = [{"id": f"F{k}", "label": "target", "mosaic_xy": list(scale * u), "nav_uv": list(u), "p_N_m": list(q),
               "size_mm": 10.0} for k, (u, q) in enumerate(zip(uv, Q))]
        return {"findings": fs, "mosaic": {"scale": scale, "origin_uv": [0.0, 0.0]}}

    da, db = doc(P), doc(Pb)
    xa = np.array([f["mosaic_xy"] for f in da["findings"]])
    xb = np.array([f["mosaic_xy"] for f in db["findings"]])
    H = cv2.findHomography(xb[4:10], xa[4:10], 0)[0]  # a registration the middle of the surface dominates
    gsd = 3.0 / 500 * 1000 / scale  # mm per mosaic px at 3 m
    err_h = np.linalg.norm(cv2.perspectiveTransform(xb[None], H)[0] - xa, axis=1) * gsd
    assert err_h.max() > 10.0  # the parallax the homography cannot hold
    off_a, off_b, n = C.rigid_offsets(H, da, db, gsd)
    assert n == len(P)
    err_r = np.linalg.norm(cv2.perspectiveTransform(xb[None], H)[0] + off_b - xa, axis=1) * gsd
    assert err_r.max() < 1.0
    back = np.linalg.norm(off_a - (xa - cv2.perspectiveTransform(xb[None], H)[0]), axis=1) * gsd
    assert back.max() < 1.0


def test_a_texture_seen_coarser_by_the_other_run_is_unchanged():
    """A fine texture the other run captured at 0.32 instead of 0.24 mm/px: compared as it is, it correlates
    below SAME_NCC (a false change); brought to the coarser resolution first, it is unchanged."""
    import cv2

    from microinspect.report import compare as C

    rng = np.random.default_rng(1)
    fine = cv2.GaussianBlur(rng.normal(128, 40, (200, 200)), (0, 0), 0.7)
    fine = np.clip(fine, 0, 255).astype(np.uint8)
    k = 0.24 / 0.32
    coarse = cv2.resize(cv2.resize(fine, None, fx=k, fy=k, interpolation=cv2.INTER_AREA), (200, 200),
                        interpolation=cv2.INTER_LINEAR)
    a, b = _ArrayMosaic(fine), _ArrayMosaic(coarse)
    r_raw, _, q_raw, *_ = C.look_again(a, b, (100.0, 100.0), np.eye(3), size_mm=1.2, gsd_mm=0.24)
    r, _, q, *_ = C.look_again(a, b, (100.0, 100.0), np.eye(3), size_mm=1.2, gsd_mm=0.24, gsd_dst_mm=0.32)
    assert not C._unchanged(r_raw, q_raw)
    assert C._unchanged(r, q) and r > r_raw


def test_dark_paint_at_the_background_grey_is_still_covered():
    """A car's dark paint is the mosaic's background grey: coverage comes from the captures' footprints, so a
    rust spot gone from it is looked at (and found changed), not 'unseen'."""
    from microinspect.report import compare as C

    class Covered(_ArrayMosaic):
        def covered(self, x0, y0, x1, y1):
            return np.ones((y1 - y0, x1 - x0), bool)

    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[0:200, 0:200]
    paint = np.clip(38 + rng.normal(0, 0.6, (200, 200)), 0, 255).astype(np.uint8)
    spot = paint.copy()
    spot[np.hypot(xx - 100, yy - 100) <= 8] = 90
    old = C.look_again(_ArrayMosaic(spot), _ArrayMosaic(paint), (100.0, 100.0), np.eye(3), 8.0, 0.5)
    assert not np.isfinite(old.r)  # the grey-level test: nothing covered, unseen
    lk = C.look_again(Covered(spot), Covered(paint), (100.0, 100.0), np.eye(3), 8.0, 0.5)
    assert lk.covered == 1.0 and C._verdict(lk) == "changed"


def test_the_seam_outlines_drawn_on_the_mosaic_are_not_read_as_surface(tmp_path):
    """The report draws a refused capture's outline over its tiles; compare reads the tiles with that line filled
    in from the image beside it."""
    import cv2

    from microinspect.report import compare as C

    rng = np.random.default_rng(3)
    clean = np.clip(cv2.GaussianBlur(rng.normal(50, 30, (128, 128)), (0, 0), 3.0), 0, 255).astype(np.uint8)
    poly = np.array([[20.0, 20.0], [100.0, 22.0], [98.0, 100.0], [22.0, 98.0]])
    drawn = cv2.cvtColor(clean, cv2.COLOR_GRAY2BGR)
    cv2.polylines(drawn, [np.round(poly * 4).astype(np.int32)], True, (255, 0, 255), 3, cv2.LINE_AA, 2)
    (tmp_path / "tiles" / "0").mkdir(parents=True)
    for c in (0, 1):
        for r in (0, 1):
            cv2.imwrite(str(tmp_path / "tiles" / "0" / f"{c}_{r}.png"), drawn[r * 64:(r + 1) * 64, c * 64:(c + 1) * 64])
    doc = {"pyramid": {"tile": 64, "ext": "png", "levels": [{"width": 128, "height": 128,
                                                            "tiles": [[0, 0], [1, 0], [0, 1], [1, 1]]}]},
           "tiles_dir": "tiles", "captures": [{"corners_M": poly.tolist(), "registration": "refused: low texture",
                                               "tied": 1}]}
    line = np.zeros((128, 128), np.uint8)
    cv2.polylines(line, [np.round(poly).astype(np.int32)], True, 1, 3)
    raw = cv2.cvtColor(drawn, cv2.COLOR_BGR2GRAY).astype(int)
    read = C._Mosaic(tmp_path, doc).region(0, 0, 128, 128).astype(int)
    on = line.astype(bool)
    assert np.abs(raw - clean)[on].mean() > 20  # the drawn line as the tiles hold it
    assert np.abs(read - clean)[on].mean() < 0.3 * np.abs(raw - clean)[on].mean()


def test_features_for_aligning_mosaics_skip_the_drawn_seams():
    """Two runs of one plan draw their refused captures' outlines at the same places of their own mosaics:
    features on those lines would align the outlines. The feature mask leaves them out (and what no capture
    covers), keeping the surface inside the footprints (the guided refinement leaves dark paint out too)."""
    import cv2

    from microinspect.report import compare as C

    img = np.full((200, 200), 90, np.uint8)
    img[:, :60] = 38  # dark paint
    poly = np.array([[30.0, 30.0], [170.0, 30.0], [170.0, 170.0], [30.0, 170.0]])
    cv2.polylines(img, [np.round(poly).astype(np.int32)], True, 160, 3)
    doc = {"captures": [{"corners_M": poly.tolist(), "registration": "refused: low texture", "tied": 0}]}
    _, mask = C._feature_mask(doc, img, 0)
    assert mask[100, 100] == 255 and mask[100, 50] == 255  # the surface inside the footprint, dark or not
    assert mask[30, 100] == 0 and mask[100, 170] == 0  # on the drawn outline
    assert mask[5, 100] == 0  # outside every capture
    _, guided = C._feature_mask(doc, img, 0, dark=False)
    assert guided[100, 100] == 255 and guided[100, 50] == 0


def test_a_finding_pairs_through_the_alignment_alone_where_the_image_match_locks_a_period_off():
    """On a repeating grid the neighbourhood's image match can land one period off; the landings still hold
    the alignment's own, so a persisting whitefly is paired, not called gone and new."""
    from microinspect.report import compare as C

    xb = np.array([[100.0, 100.0]])
    H = np.eye(3)
    period = 40.0

    def period_off(Hj, x, j):  # what a context match locked on the grid's next cell gives
        return np.asarray(x, float) + [period, 0.0]

    got = C.landings(xb, [[H], [H], [H]], period_off)
    assert len(got) == 2 + 3
    assert min(np.linalg.norm(g[0] - xb[0]) for g in got) < 1e-9  # the alignment's own landing is there
    assert np.allclose(got[-1][0], xb[0] + [period, 0.0])  # the neighbours' drift, refined, last


def test_two_alignments_a_grid_cell_apart_disagree():
    """Mosaic features on a repeating grid can align a few cells off; against the partition frames' alignment
    that reads as a disagreement beyond ALIGN_AGREE_MM, while the partition frames' own few-centimetre error
    does not."""
    from microinspect.report import compare as C

    doc_b = {"mosaic": {"width": 4000, "height": 2000}}
    H = np.eye(3)
    off = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    off[0, 2] = 2000.0  # 0.5 m at 0.25 mm/px
    assert C._disagree_mm(H, off, doc_b, 0.25) == pytest.approx(500.0)
    assert C._disagree_mm(H, off, doc_b, 0.25) > C.ALIGN_AGREE_MM
    near = np.eye(3)
    near[0, 2] = 120.0  # 30 mm
    assert C._disagree_mm(H, near, doc_b, 0.25) < C.ALIGN_AGREE_MM


def test_the_bench_measures_a_capture_on_the_surface_not_at_the_background_its_centre_sees(tmp_path):
    """The bench's mosaic error (``bench report``): a capture whose principal point looks past the surface's
    edge is measured at the grid pixel nearest it whose true ray meets the surface (here 0.5 nav px off: 1 mosaic
    px at scale 2), not at the background its centre sees (whose parallax between the cameras puts it 30 nav px
    away from where the capture's plane places it)."""
    from microinspect.bench.report import _capture_key, placement_errors
    from microinspect.geometry.transforms import RigidTransform

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(8), rows=1, cols=2, refused=())
    folder = load_run_folder(run.path)
    layout = layout_mosaic(folder, refine=False)
    layout.scale, K = 2.0, folder.model.K_nav
    w, h = layout.ins_size
    gu, gv = np.meshgrid(np.linspace(0, w - 1, 3), np.linspace(0, h - 1, 3))
    uv = np.column_stack([gu.ravel(), gv.ravel()])
    hits = {}
    for k, p in enumerate(layout.placed):
        true_uv = layout.mosaic_to_nav(p.to_mosaic(uv)) + [0.5, 0.0]
        hit = np.array([K.backproject(q, 3.0) for q in true_uv])
        on = np.ones(len(uv), bool)
        if k == 0:  # the centre sees the background 10 m away, 30 nav px off the plane's point
            hit[4], on[4] = K.backproject(true_uv[4] + [30.0, 0.0], 10.0), False
        hits[_capture_key(p.capture.stamp_s, p.capture.task)] = (uv, hit, on)
    v, foot, off_axis = placement_errors(layout, hits, RigidTransform(), K)
    assert off_axis == 1
    assert np.allclose(v, [[-1.0, 0.0], [-1.0, 0.0]], atol=1e-6)
    assert np.allclose(foot, 1.0, atol=1e-6)


def test_the_bench_splits_a_placement_error_into_the_captures_own_frame_and_its_link_to_the_partition(tmp_path):
    """``bench report``'s split of the mosaic error (:func:`placement_parts`): capture 0's navigation frame is
    the partition's and its true point lies 0.5 nav px beside where it is placed: all of it is its own frame's
    (the model's prediction, the registration, the plane). Capture 1's navigation frame is turned 0.1 deg from
    the partition's and its true point lies exactly where the placement draws it in that frame: all of its error
    is the link's (the shift it took to P is not the true one)."""
    from scipy.spatial.transform import Rotation

    from microinspect.bench.report import _capture_key, placement_errors, placement_parts
    from microinspect.geometry.transforms import RigidTransform

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(8), rows=1, cols=2, refused=())
    folder = load_run_folder(run.path)
    layout = layout_mosaic(folder, refine=False)
    K = folder.model.K_nav
    w, h = layout.ins_size
    gu, gv = np.meshgrid(np.linspace(0, w - 1, 3), np.linspace(0, h - 1, 3))
    uv = np.column_stack([gu.ravel(), gv.ravel()])
    turned = RigidTransform(Rotation.from_euler("y", 0.1, degrees=True).as_matrix(), np.zeros(3))
    hits, navs = {}, {}
    for k, p in enumerate(layout.placed):
        key = _capture_key(p.capture.stamp_s, p.capture.task)
        own_uv = layout.mosaic_to_nav(p.to_mosaic(uv)) - p.link_nav  # where it is drawn in its own frame
        if k == 0:
            navs[key] = RigidTransform()
            hit = np.array([K.backproject(q, 3.0) for q in own_uv + p.link_nav + [0.5, 0.0]])
        else:
            navs[key] = turned
            hit = turned.apply(np.array([K.backproject(q, 3.0) for q in own_uv]))
        hits[key] = (uv, hit, np.ones(len(uv), bool))
    v, _, _ = placement_errors(layout, hits, RigidTransform(), K)
    own, link = placement_parts(layout, hits, navs, RigidTransform(), K)
    assert np.allclose(own + link, v, atol=1e-6)
    assert np.allclose(own[0], v[0], atol=1e-6) and np.allclose(own[0], [-0.5 * layout.scale, 0.0], atol=1e-6)
    assert np.allclose(link[1], v[1], atol=1e-6) and np.allclose(own[1], 0.0, atol=1e-6)
    assert np.linalg.norm(v[1]) > 0.25 * layout.scale  # 0.1 deg is about 0.3 nav px


def test_the_refinement_moves_placements_not_what_the_planes_draw_off(tmp_path, monkeypatch):
    """Every capture's plane tilted 15 deg about the rows' axis, as a plane fitted across a step of the surface
    is (the car's body below its cabin): each capture draws its frame's edges off by the parallax of the plane's
    depth error there, and the pairs between the rows are that much off (1.5 mosaic px here, 4-14 px on the
    car). The refinement takes that parallax out of each pair (the surface between two windows at their measured
    depths): the principal points stay where they truly are, where the raw pairs moved them."""
    import math

    import microinspect.report.mosaic as mosaic
    from microinspect.report.surface import Plane

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(9), rows=2, cols=3, refused=tuple(range(6)))

    def tilted(model, c, pts, **kw):
        n = np.array([0.0, math.sin(math.radians(15.0)), -math.cos(math.radians(15.0))])
        return Plane(n=n, offset=float(n.dot(model.K_nav.backproject(c.center_uv, c.depth_m))))

    monkeypatch.setattr(mosaic, "local_plane", tilted)
    folder = load_run_folder(run.path)

    def err(layout):
        return layout.scale * np.linalg.norm(layout.mosaic_to_nav(layout.centers_M()) - run.centers_uv, axis=1)

    assert err(layout_mosaic(folder, refine=False)).max() < 0.01
    refined = layout_mosaic(folder)
    assert len(refined.pairs) >= 7
    assert err(refined).max() < 0.2


def test_each_capture_is_linked_to_the_partition_frame_by_its_own_navigation_frame(tmp_path):
    """The drone moved (0.13, -0.08) nav px between the partition frame and every capture, and the tracker saw
    that motion 0.2 px off (what pairs of captures cannot see when it is common to them): placed by the tracked
    shift every capture is 0.2 px off; linked by its own navigation frame (nav/, matched against plan/'s), within
    0.03 px, a run whose captures register on their texture too (linked near each window). Without nav/ the
    tracked shift stands."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(7), rows=2, cols=3, refused=tuple(range(6)),
                              plan=True)
    m = np.array([0.13, -0.08])  # a partition pixel uv lies at uv - m in each capture's navigation frame
    nav = cv2.cvtColor(cv2.imread(str(run.path / "plan" / "nav.png")), cv2.COLOR_BGR2GRAY)
    moved = cv2.warpAffine(nav, np.float32([[1, 0, -m[0]], [0, 1, -m[1]]]), nav.shape[::-1], flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE)
    (run.path / "nav").mkdir()
    paths = sorted((run.path / "captures").glob("*.json"))
    for p in paths:
        doc = json.loads(p.read_text())
        reg = doc["registration"]
        reg["predicted_center_uv"] = (np.array(reg["predicted_center_uv"]) - m).tolist()
        doc["center_uv"] = (np.array(doc["center_uv"]) - m + [0.0, 0.2]).tolist()
        p.write_text(json.dumps(doc))
        cv2.imwrite(str(run.path / "nav" / p.with_suffix(".png").name), moved)

    def err(layout):
        return np.linalg.norm(layout.mosaic_to_nav(layout.centers_M()) - run.centers_uv, axis=1)

    linked = layout_mosaic(load_run_folder(run.path), refine=False)
    assert all(p.linked for p in linked.placed) and err(linked).max() < 0.03
    assert np.allclose([p.link_nav for p in linked.placed], m, atol=0.03)
    for p in paths:  # registered on their texture: linked near each window
        doc = json.loads(p.read_text())
        doc["registration"].update(ok=True, measured_center_uv=doc["registration"]["predicted_center_uv"],
                                   residual_px=[0.0, 0.0], reason=None)
        p.write_text(json.dumps(doc))
    textured = layout_mosaic(load_run_folder(run.path), refine=False)
    assert all(p.linked for p in textured.placed) and err(textured).max() < 0.03
    shutil.rmtree(run.path / "nav")
    for p in paths:
        doc = json.loads(p.read_text())
        doc["registration"].update(ok=False, measured_center_uv=None, residual_px=None)
        p.write_text(json.dumps(doc))
    tracked = layout_mosaic(load_run_folder(run.path), refine=False)
    assert not any(p.linked for p in tracked.placed) and np.all(np.abs(err(tracked) - 0.2) < 0.01)


def test_a_border_registration_counts_with_the_spread_of_its_tolerance(tmp_path, monkeypatch):
    """Two overlapping captures that disagree by 0.2 nav px: one registered on texture (0.15 px), one on a border
    quantised to +-0.5 px (anywhere inside alike: 0.29 px). The refinement moves the border capture by
    0.29^2 / (0.29^2 + 0.15^2) = 0.79 of the disagreement, not half of it as two equal priors would."""
    import microinspect.report.mosaic as mosaic

    monkeypatch.setattr(mosaic, "PRIOR_SIGMA_AFFINE", 1e-3)  # translations only: the split is the priors' alone
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(10), rows=1, cols=2, refused=())
    p0, p1 = sorted((run.path / "captures").glob("*.json"))
    doc = json.loads(p0.read_text())
    doc["registration"].update(mode="border", direction_uv=[0.0, 1.0], tolerance_px=0.5)
    p0.write_text(json.dumps(doc))
    doc = json.loads(p1.read_text())
    doc["center_uv"] = (np.array(doc["center_uv"]) + [0.0, 0.2]).tolist()  # its tracked shift 0.2 px off
    p1.write_text(json.dumps(doc))
    folder = load_run_folder(run.path)
    before = layout_mosaic(folder, refine=False).centers_M()
    after = layout_mosaic(folder).centers_M()
    moved = (after - before)[:, 1]
    share = moved[0] / (moved[0] - moved[1])
    assert share == pytest.approx(0.29 ** 2 / (0.29 ** 2 + 0.15 ** 2), abs=0.05)


def test_the_parts_of_one_object_join_into_one_finding_with_their_union():
    """A caterpillar boxed in three segments 1-2 px apart is one object spanning their union; two 6 px insects
    4 px apart (over half a box's side) stay two, and so do touching boxes of different labels, and a small box
    10 px from a large one (its reach is the small one's)."""
    from microinspect.report.findings import box_gap, join_parts

    def det(x0, y0, x1, y1, label="target", score=0.7):
        return {"det": {"label": label, "score": score}, "box": np.array([x0, y0, x1, y1], float)}

    segments = [[det(0, 0, 20, 8)], [det(22, 2, 40, 10)], [det(41, 4, 60, 14, score=0.9)]]
    insects = [[det(100, 100, 106, 106)], [det(110, 100, 116, 106)]]
    other = [[det(200, 0, 210, 10)], [det(211, 0, 221, 10, label="dent")]]
    big = [[det(300, 0, 500, 200)], [det(510, 0, 518, 8)]]
    objs = join_parts(segments + insects + other + big)
    assert sorted(len(o) for o in objs) == [1, 1, 1, 1, 1, 1, 3]
    cat = next(o for o in objs if len(o) == 3)
    boxes = np.array([d["box"] for g in cat for d in g])
    assert np.allclose([boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()], [0, 0, 60, 14])
    assert box_gap([0, 0, 10, 10], [5, 5, 20, 20]) == 0.0 and box_gap([0, 0, 1, 1], [4, 5, 6, 6]) == 5.0


def test_a_weak_finding_is_claimed_changed_only_on_strong_evidence():
    """A finding the blob detector barely passed, whose place the other image still shows at 0.7 correlation,
    is unchanged; at 0.3 it is changed, and so is a strong finding at 0.7. A neighbourhood across the surface's
    outline that was not found again is unseen."""
    from microinspect.report import compare as C

    look = C.Look(r=0.7, covered=1.0, core_ratio=0.8, context_r=0.95, context_spread=20.0)
    assert C._verdict(look, weak=True) == "unchanged"
    assert C._verdict(look, weak=False) == "changed"
    assert C._verdict(look._replace(r=0.3), weak=True) == "changed"
    assert C._verdict(look._replace(core_ratio=3.0), weak=True) == "changed"
    edge = look._replace(context_spread=C.OUTLINE_SPREAD + 10, context_r=0.2)
    assert C._verdict(edge) == "unseen" and C._verdict(edge._replace(context_r=math.nan)) == "unseen"
    # Found again or not: across the outline the background behind the surface moves with the stand-off.
    assert C._verdict(edge._replace(context_r=0.9)) == "unseen"
    blob = {"summary": {"components": {"detector": {"name": "blob", "params": {}}}}}
    yolo = {"summary": {"components": {"detector": {"name": "yolo-onnx", "params": {}}}}}
    assert C._weak(blob, {"score": 0.55}) and not C._weak(blob, {"score": 0.8})
    assert not C._weak(yolo, {"score": 0.55})


def test_findings_lie_on_the_partitions_depth_where_it_is_kept(tmp_path):
    """With plan/depth.png a finding's position is where its navigation ray meets the depth around it, not the
    window's plane: the depth written 40 mm deeper than the plane the captures were placed on moves every finding
    40 mm along the optical axis; a hole in the depth (or no depth file: an older folder) leaves the window's plane."""
    from microinspect.pipeline.plan_from import depth_from_png, depth_to_png
    from microinspect.report.findings import locate_findings, partition_depth

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(6), rows=2, cols=3, refused=(), plan=True)
    folder = load_run_folder(run.path)
    layout = layout_mosaic(folder)
    depth = partition_depth(folder)
    assert depth is not None and np.nanmax(np.abs(depth - 3.0)) < 1e-6
    on_depth = locate_findings(layout, folder.model, depth=depth)
    on_planes = locate_findings(layout, folder.model)
    assert len(on_depth) == len(on_planes) == len(run.targets_N_m)
    for a, b in zip(on_depth, on_planes, strict=True):
        assert 1000 * np.linalg.norm(a.p_N_m - b.p_N_m) < 0.5  # the same flat surface either way
        assert 1000 * np.min(np.linalg.norm(run.targets_N_m - a.p_N_m, axis=1)) < 1.0

    deeper = depth + 0.040
    hole = on_depth[0].nav_uv
    deeper[int(round(hole[1])) - 3:int(round(hole[1])) + 4, int(round(hole[0])) - 3:int(round(hole[0])) + 4] = np.nan
    moved = locate_findings(layout, folder.model, depth=deeper)
    assert 1000 * np.linalg.norm(moved[0].p_N_m - on_planes[0].p_N_m) < 0.5  # no depth there: the window's plane
    for a, b in zip(moved[1:], on_planes[1:], strict=True):
        assert 1000 * (a.p_N_m[2] - b.p_N_m[2]) == pytest.approx(40.0, abs=0.5)
        ray = b.p_N_m / b.p_N_m[2]
        assert np.allclose(a.p_N_m, ray * a.p_N_m[2], atol=1e-6)  # on the same navigation ray
    # The file round-trips millimetres, unknown as 0, and the report reads it (not the planes) when it is there.
    png = depth_to_png(np.array([[3.0, np.nan], [0.0, 70.0]]))
    assert png.dtype == np.uint16 and png.tolist() == [[3000, 0], [0, 0]]
    assert np.isnan(depth_from_png(png)[0, 1]) and depth_from_png(png)[0, 0] == pytest.approx(3.0)
    cv2.imwrite(str(run.path / "plan" / "depth.png"), depth_to_png(np.nan_to_num(deeper, nan=0.0)))
    doc = json.loads((build_report(run.path).folder / "report.json").read_text())
    got = {f["id"]: f["p_N_m"][2] for f in doc["findings"]}
    assert sorted(got.values())[-1] - max(f.p_N_m[2] for f in on_planes) == pytest.approx(0.040, abs=1e-3)


def test_a_detection_off_the_partitions_surface_mask_is_listed_apart_not_as_a_finding(tmp_path):
    """A detection whose centre lies outside plan/mask.png (the background at the surface's outline) is not a
    finding: the report lists it under off_surface with its capture and navigation pixel, and the page says so;
    a mask of another size than the navigation camera's (a damaged folder) is not read."""
    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(6), rows=2, cols=3, refused=(), plan=True)
    before = json.loads((build_report(run.path).folder / "report.json").read_text())
    assert before["off_surface"] == [] and len(before["findings"]) == len(run.targets_N_m)
    gone = before["findings"][0]
    u, v = (int(round(x)) for x in gone["nav_uv"])
    mask = cv2.imread(str(run.path / "plan" / "mask.png"), cv2.IMREAD_GRAYSCALE)
    mask[v - 3:v + 4, u - 3:u + 4] = 0
    cv2.imwrite(str(run.path / "plan" / "mask.png"), mask)
    res = build_report(run.path)
    doc = json.loads((res.folder / "report.json").read_text())
    assert len(doc["findings"]) == len(before["findings"]) - 1 and res.off_surface == len(doc["off_surface"]) >= 1
    assert all(np.hypot(f["nav_uv"][0] - u, f["nav_uv"][1] - v) > 3 for f in doc["findings"])
    assert {o["capture"] for o in doc["off_surface"]} == set(gone["captures"])
    for o in doc["off_surface"]:
        assert np.hypot(o["nav_uv"][0] - gone["nav_uv"][0], o["nav_uv"][1] - gone["nav_uv"][1]) < 1.0
    html = (run.path / "report.html").read_text()
    assert "off the surface" in html and "not counted as findings" in html
    cv2.imwrite(str(run.path / "plan" / "mask.png"), mask[:100, :100])
    assert len(json.loads((build_report(run.path).folder / "report.json").read_text())["findings"]) == len(
        before["findings"])


def test_on_smooth_paint_a_place_that_still_correlates_is_unchanged():
    """On a smooth surface (the neighbourhood's grey levels spread under SMOOTH_SPREAD) the core ratio measures
    pixel noise: a finding whose place still correlates at SMOOTH_NCC is unchanged even with its core over
    CORE_RATIO_MAX; one that does not correlate is changed, and on bark the core ratio still decides."""
    from microinspect.report import compare as C

    paint = C.Look(r=0.9, covered=1.0, core_ratio=3.0, context_r=0.95, context_spread=C.SMOOTH_SPREAD - 5)
    assert C._verdict(paint) == "unchanged"
    assert C._verdict(paint._replace(r=C.SMOOTH_NCC - 0.3)) == "changed"
    assert C._verdict(paint._replace(context_spread=C.SMOOTH_SPREAD + 10)) == "changed"


def test_a_part_of_an_object_the_other_run_found_reaches_as_far_as_the_object():
    """An egg cluster's 5 mm patch beside the other day's 17 mm cluster is on it within 0.75 x 17 mm; two insects
    are matched one to one only (no reach beyond the match's); a huge false box reaches PART_ACROSS_MAX_MM."""
    from microinspect.report import compare as C

    assert C.part_reach_mm(5.0, 17.0) == pytest.approx(C.PART_SIZE_SHARE * 17.0)
    assert C.part_reach_mm(1.5, 1.4) == 0.0 and C.part_reach_mm(6.0, 6.0) == 0.0
    assert C.part_reach_mm(162.0, 20.0) == C.PART_ACROSS_MAX_MM


def _spread(run_path, spread: dict) -> None:
    """Sets ``registration.spread_px`` of the synthetic run's captures (index -> value, None: not registered)."""
    for p in sorted((run_path / "captures").glob("*.json")):
        k = int(p.name[:4])
        if k in spread:
            doc = json.loads(p.read_text())
            doc["registration"]["spread_px"] = spread[k]
            p.write_text(json.dumps(doc))


def test_a_texture_match_of_unknown_accuracy_is_placed_by_the_model(tmp_path):
    run = _row_with_capture_2_off(tmp_path)
    # The run recorded its matches' spread; capture 2's halves could not be registered (None).
    _spread(run.path, {0: 0.05, 1: 0.05, 2: None, 3: 0.05})
    layout = layout_mosaic(load_run_folder(run.path), refine=False)
    c = layout.mosaic_to_nav(layout.centers_M()) * layout.scale
    t = run.centers_uv * layout.scale
    assert [p.measured for p in layout.placed] == [True, True, False, True]
    assert max(float(np.linalg.norm((c[j] - c[i]) - (t[j] - t[i]))) for i, j in ((1, 2), (2, 3))) < 1.0


def test_a_pair_link_far_beyond_the_priors_is_refused(tmp_path):
    from microinspect.report import mosaic as M

    run = write_synthetic_run(tmp_path / "run", np.random.default_rng(4), rows=1, cols=4, refused=())
    layout = layout_mosaic(load_run_folder(run.path), refine=False)
    c = layout.centers_M()
    links = [(i, i + 1, (c[i] + c[i + 1]) / 2, np.zeros(2), 0.99) for i in range(3)]
    links += [(1, 2, (c[1] + c[2]) / 2 + [0, 10.0 * k], np.array([0.0, 120.0]), 0.99) for k in range(4)]
    M._refine(layout, links)
    assert max(float(np.linalg.norm(p.shift_px)) for p in layout.placed) < 0.5
    assert len(layout.pairs) == 3

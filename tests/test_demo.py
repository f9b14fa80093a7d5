"""``microinspect demo``: the library function, its pointing, the PNG and the command line."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from microinspect.cli.demo import demo, format_result, run_demo, simulation_rig
from microinspect.cli.main import main
from microinspect.errors import InputError
from microinspect.geometry import gimbal_rotation
from microinspect.planning.partition import visit_order


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    return run_demo(tmp_path_factory.mktemp("demo"))


def test_demo_writes_the_png(result):
    assert result.png_path.name == "demo.png" and result.png_path.is_file()
    img = cv2.imread(str(result.png_path))
    assert img is not None and img.shape[1] == 2 * 640 and img.shape[0] > 2 * 480
    # the drawing is not blank: the trunk is shaded and the windows are outlined
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50


def test_every_window_points_the_inspection_axis_at_its_centre(result):
    model = simulation_rig()
    assert result.windows and all(w.pan_rad is not None for w in result.windows)
    uv = np.array([w.window.center_uv for w in result.windows])
    depth = np.array([w.depth.depth_m for w in result.windows])
    R = gimbal_rotation(np.array([w.pan_rad for w in result.windows]), np.array([w.tilt_rad for w in result.windows]))
    uv_I = model.nav_to_ins(uv, depth, R)
    np.testing.assert_allclose(uv_I, np.broadcast_to(model.K_ins.principal_point, uv_I.shape), atol=1e-6)


def test_rig_matches_the_simulated_calibration():
    model = simulation_rig()
    N_T_G = model.N_T_G
    np.testing.assert_array_equal(N_T_G.R, [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    # the navigation camera 0.10 m ahead of and 0.25 m above the gimbal centre (G is FRD)
    np.testing.assert_allclose(model.G_T_N.t, [0.10, 0.0, -0.25])
    np.testing.assert_allclose(N_T_G.t, [0.0, 0.25, -0.10], atol=1e-12)
    assert (model.K_nav.fx, model.K_ins.fx) == (pytest.approx(184.75, abs=0.01), pytest.approx(6089.19, abs=0.01))


def test_demo_sweep_summary(result):
    assert [w.index for w in result.windows] == list(range(len(result.windows)))
    wins = [w.window for w in result.windows]
    assert wins == visit_order(wins, "serpentine")
    assert result.partitioner == "complete" and len(wins) == result.windows_complete
    assert result.coverage_complete == 1.0 and result.coverage_paper < result.coverage_complete
    assert 0 < result.travel_serpentine_rad < result.travel_paper_rad
    assert all(w.depth.source == "mask" for w in result.windows)
    text = format_result(result)
    assert "gimbal travel over the sweep" in text and "coverage-complete 100.00%" in text
    assert len(text.splitlines()) == len(wins) + 3 + 5


def test_demo_paper_partition_and_order(tmp_path):
    r = run_demo(tmp_path, order="paper", partitioner="paper", occupancy=0.3, overlap=0.5)
    wins = [w.window for w in r.windows]
    assert len(wins) == r.windows_paper and wins == visit_order(wins, "paper")
    assert not any(w.rescued for w in wins)
    with pytest.raises(InputError, match="partitioner"):
        run_demo(tmp_path, partitioner="greedy")
    with pytest.raises(InputError, match="order"):
        run_demo(tmp_path, order="random")


def test_demo_command(tmp_path):
    out = CliRunner().invoke(demo, ["--out", str(tmp_path / "d"), "--order", "paper", "--occupancy", "0.3"])
    assert out.exit_code == 0, out.output
    assert (tmp_path / "d" / "demo.png").is_file()
    assert "paper order" in out.output and "pan deg" in out.output


def test_demo_bad_option_is_one_line(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--overlap", "1.5"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: overlap: expected 0 <= overlap < 1") and "\n" not in err

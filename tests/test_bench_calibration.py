"""``bench calibration``'s protocol part: the real rig beside the simulation rig, and the default's goal."""

import json

import pytest
from click.testing import CliRunner

from microinspect.bench.calibration import NESTED, cli, format_protocol, run_protocol


def test_protocol_part_prints_both_rigs_side_by_side_and_a_json_line():
    res = CliRunner().invoke(cli, ["--part", "protocol", "--protocol-trials", "1"])
    assert res.exit_code == 0, res.output
    lines = res.output.strip().splitlines()
    assert "real rig" in lines[1] and "sim rig" in lines[1]
    assert any(line.startswith("auto ") for line in lines) and any(line.startswith("opencv-handeye") for line in lines)
    out = json.loads(lines[-1])["protocol_rigs"]
    assert set(out["rigs"]) == {"real", "sim"}
    assert out["rigs"]["real"]["cameras"] == {"nav": [672, 376, 263.29], "ins": [1280, 720, 8070.0]}
    assert set(NESTED) <= set(out["rigs"]["real"]["methods"])


@pytest.mark.slow
def test_default_is_within_10_percent_of_the_best_nested_model_on_the_real_rig():
    out = run_protocol(trials=12, seed=1, rigs=("real",))
    assert out["goals"]["real/auto_within_10pct_of_best_nested"], format_protocol(out)

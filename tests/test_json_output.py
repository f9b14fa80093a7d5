"""What microinspect writes as JSON is standard JSON: jq, a browser's JSON.parse and pandas read it."""

import json
import math

import numpy as np
import pytest

from microinspect.interfaces.values import json_default, json_text
from microinspect.io.run_folder import write_json_atomic


def _strict(text: str):
    def refuse(name):
        raise ValueError(f"not standard JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def test_json_text_writes_non_finite_numbers_as_null_everywhere():
    doc = {"a": math.nan, "b": [1.0, math.inf, -math.inf], "c": np.array([np.nan, 2.0]), "d": np.float32(np.nan),
           "e": (np.int64(3), np.bool_(True))}
    got = _strict(json_text(doc))
    assert got == {"a": None, "b": [1.0, None, None], "c": [None, 2.0], "d": None, "e": [3, True]}


def test_json_text_cleans_what_the_default_converter_returns():
    class Holder:
        def __init__(self, values):
            self.values = values

    def default(x):
        if isinstance(x, Holder):
            return {"values": np.asarray(x.values)}
        return json_default(x)

    got = _strict(json_text({"h": Holder([math.nan, 1.5])}, default=default))
    assert got == {"h": {"values": [None, 1.5]}}
    with pytest.raises(TypeError):
        json_text({"x": object()})


def test_a_summary_written_atomically_is_standard_json(tmp_path):
    path = tmp_path / "summary.json"
    write_json_atomic(path, {"estimator": {"pos_err_corr_time_s": [math.nan, math.nan, 0.4]}}, indent=1,
                      default=json_default)
    assert _strict(path.read_text()) == {"estimator": {"pos_err_corr_time_s": [None, None, 0.4]}}
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())

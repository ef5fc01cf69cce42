"""diffsusp.files: a run's files all or none, JSON with non-finite values as null, CSV cells, TOML literals."""

import json
import math
import tomllib

import numpy as np
import pytest

from diffsusp.io import files


def test_outputs_move_into_place_only_when_the_run_ends_well(tmp_path):
    out = tmp_path / "run"
    with files.Outputs(str(out)) as o:
        o.text("a.txt", "one\n")
        o.json("b.json", {"x": 1.0})
        assert not (out / "a.txt").exists()  # staged, not yet in place
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.json"]

    with pytest.raises(RuntimeError):
        with files.Outputs(str(out)) as o:
            o.text("a.txt", "two\n")
            o.text("c.txt", "three\n")
            raise RuntimeError("the figure failed")
    assert (out / "a.txt").read_text() == "one\n"  # the earlier run's file as it was
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.json"]


def test_a_failed_run_leaves_no_folder_it_made(tmp_path):
    out = tmp_path / "new"
    with pytest.raises(ValueError):
        with files.Outputs(str(out)) as o:
            o.text("a.txt", "x")
            raise ValueError
    assert not out.exists()


def test_json_writes_non_finite_values_as_null_and_numpy_as_numbers():
    doc = {"a": float("nan"), "b": np.array([1.5, np.inf, -2.0]), "c": np.int64(3), "d": np.float32(0.25),
           "e": [np.bool_(True), None]}
    back = json.loads(files.to_json(doc))
    assert back == {"a": None, "b": [1.5, None, -2.0], "c": 3, "d": 0.25, "e": [True, None]}
    assert "[1.5, null, -2.0]" in files.to_json(doc)  # a short array on one line


@pytest.mark.parametrize("value", [True, 3, 0.1, 1.2e9, -5e-7, "a \"quoted\" path\\x", [1, [2.5, "b"]],
                                   {"accumulator.volume_L": 1.0, "name": "off"}])
def test_toml_literals_read_back_to_the_same_value(value):
    assert tomllib.loads(f"v = {files.toml_value(value)}")["v"] == value


def test_csv_cells_exact_or_to_digits_and_non_finite_empty():
    assert files.format_cell(0.1) == "0.1" and float(files.format_cell(math.pi)) == math.pi
    assert files.format_cell(math.pi, 3) == "3.14"
    assert files.format_cell(float("nan")) == "" and files.format_cell(np.float64(np.inf)) == ""
    assert files.unit_of("p_FL_bar") == "bar" and files.unit_of("dynamic_tyre_load") == "-"

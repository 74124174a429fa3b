"""MetricsLog: the CSV (and JSON-lines) rows the learner loop and the encoder's training append."""

import csv
import json

import jax.numpy as jnp
import numpy as np

from gsrl_jax.metrics_log import MetricsLog


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def test_rows_are_appended_under_one_header(tmp_path):
    log = MetricsLog(tmp_path / "m.csv", tmp_path / "m.jsonl")
    log.write({"step": 50, "loss": jnp.float32(0.25), "name": "a,b"})
    log.write({"step": 100, "loss": np.float64(0.125), "name": "c"})
    assert _rows(tmp_path / "m.csv") == [["step", "loss", "name"], ["50", "0.25", "a,b"], ["100", "0.125", "c"]]
    lines = [json.loads(x) for x in (tmp_path / "m.jsonl").read_text().splitlines()]
    assert lines == [{"step": 50, "loss": 0.25, "name": "a,b"}, {"step": 100, "loss": 0.125, "name": "c"}]


def test_a_resumed_process_keeps_the_files_columns(tmp_path):
    """A second writer (a resumed run) appends without a second header, in the header's column
    order; a key the header lacks is dropped and a missing one left empty."""
    MetricsLog(tmp_path / "m.csv").write({"step": 1, "a": 1.5, "b": 2.5})
    MetricsLog(tmp_path / "m.csv").write({"b": 4.0, "step": 2, "extra": 9.0})
    MetricsLog(tmp_path / "m.csv").write({"step": 3, "a": 5.0})
    assert _rows(tmp_path / "m.csv") == [["step", "a", "b"], ["1", "1.5", "2.5"], ["2", "", "4.0"], ["3", "5.0", ""]]

"""Append-only metric logs: one CSV row per logged step, and optionally the same rows as JSON lines.

The learner's loop (metrics.csv) and the encoder's training (stage1_log.csv, eval_log.csv) write
through this. Each row is appended and flushed as it is logged, so a killed process leaves every
row it logged. The columns are fixed by the file's header: a process that appends to an existing
log (a resumed run) keeps its columns, and a new file takes the first row's keys.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path


class MetricsLog:
    def __init__(self, csv_path: str | Path, jsonl_path: str | Path | None = None):
        self.csv_path = Path(csv_path)
        self.jsonl_path = None if jsonl_path is None else Path(jsonl_path)
        self.fields: list[str] | None = None

    def write(self, row: dict) -> None:
        """Append `row`; numbers other than ints are written as floats (jax and numpy scalars too)."""
        row = {k: v if isinstance(v, (str, int)) else float(v) for k, v in row.items()}
        if self.jsonl_path is not None:
            with open(self.jsonl_path, "a") as f:
                f.write(json.dumps(row) + "\n")
        with open(self.csv_path, "a+", newline="") as f:
            if self.fields is None:
                f.seek(0)
                header = next(csv.reader(f), None)
                self.fields = header if header else list(row)
                if not header:
                    csv.writer(f).writerow(self.fields)
            csv.writer(f).writerow([row.get(k, "") for k in self.fields])

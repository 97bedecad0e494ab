"""The campaign's table on disk: one Parquet row per run, safe against Ctrl-C and SIGKILL.

Finished rows are written as small Parquet *parts* in ``OUT/parts/`` (each written to a
temporary name and renamed, so a part is either whole or absent), at the latest a second after
a row arrives: a campaign killed outright loses at most that second of runs, and ``--resume``
flies exactly the runs whose rows are missing. At the end (or on Ctrl-C) the parts are merged
into ``OUT/runs.parquet``, ordered as the spec expands, and removed. A row seen twice (a kill
between the merge and the removal) is kept once, by its run id.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

TABLE_NAME = "runs.parquet"
PARTS_DIR = "parts"
FLUSH_INTERVAL_S = 1.0
FLUSH_ROWS = 256

SCHEMA = pa.schema([
    ("run_id", pa.string()), ("index", pa.int64()), ("campaign", pa.string()), ("cell", pa.string()),
    ("kind", pa.string()), ("mission", pa.string()), ("scenario", pa.string()),
    ("controller", pa.string()), ("controller_name", pa.string()), ("backend", pa.string()),
    ("fault_schedule", pa.string()), ("replicate", pa.int64()), ("seed", pa.int64()),
    ("mass_kg", pa.float64()), ("ixx_kg_m2", pa.float64()), ("iyy_kg_m2", pa.float64()),
    ("izz_kg_m2", pa.float64()), ("thrust_coeff_n_s2", pa.float64()), ("drag_coeff_nm_s2", pa.float64()),
    ("omega_max_rad_s", pa.list_(pa.float64())), ("friction_per_s", pa.list_(pa.float64())),
    ("fault_fraction_min", pa.float64()), ("faults_json", pa.string()), ("draws_json", pa.string()),
    ("spec_json", pa.string()),
    ("status", pa.string()), ("success", pa.bool_()), ("error", pa.string()),
    ("steps", pa.int64()), ("completed", pa.bool_()), ("diverged", pa.bool_()),
    ("rmse_pos_m", pa.float64()), ("rmse_x_m", pa.float64()), ("rmse_y_m", pa.float64()),
    ("rmse_z_m", pa.float64()), ("rmse_psi_rad", pa.float64()), ("max_error_pos_m", pa.float64()),
    ("min_z_m", pa.float64()), ("max_tilt_rad", pa.float64()),
    ("rotor_bound_violations", pa.int64()), ("state_bound_violations", pa.int64()),
    ("fallbacks", pa.int64()), ("solve_ms_p50", pa.float64()), ("solve_ms_p99", pa.float64()),
    ("step_ms", pa.list_(pa.float64())), ("wall_s", pa.float64()), ("details_json", pa.string()),
])
COLUMNS: tuple[str, ...] = tuple(SCHEMA.names)


class RunStore:
    """The rows of one output directory: what is there, and the rows being added."""

    def __init__(self, out_dir: str | Path, clock: Any = time.monotonic):
        self.out = Path(out_dir)
        self.parts = self.out / PARTS_DIR
        self._clock = clock
        self._buffer: list[dict[str, Any]] = []
        self._last_flush_s = clock()
        self._part_no = 0

    @property
    def table_path(self) -> Path:
        return self.out / TABLE_NAME

    def has_rows(self) -> bool:
        """Anything from an earlier campaign in this directory."""
        return self.table_path.exists() or any(self.parts.glob("*.parquet"))

    def read_rows(self) -> list[dict[str, Any]]:
        """Every row on disk (merged table and parts), each run once."""
        tables = [pq.read_table(p, schema=SCHEMA) for p in self._files()]
        rows: dict[str, dict[str, Any]] = {}
        for t in tables:
            for row in t.to_pylist():
                rows.setdefault(row["run_id"], row)
        return list(rows.values())

    def add(self, row: dict[str, Any]) -> None:
        """Keep a finished row; written at the latest :data:`FLUSH_INTERVAL_S` later."""
        self._buffer.append(row)
        if len(self._buffer) >= FLUSH_ROWS or self._clock() - self._last_flush_s >= FLUSH_INTERVAL_S:
            self.flush()

    def tick(self) -> None:
        """Write what waits if the interval has passed (called while waiting for runs)."""
        if self._buffer and self._clock() - self._last_flush_s >= FLUSH_INTERVAL_S:
            self.flush()

    def flush(self) -> None:
        """Write the waiting rows as one part (atomically: a temporary name, then a rename)."""
        self._last_flush_s = self._clock()
        if not self._buffer:
            return
        self.parts.mkdir(parents=True, exist_ok=True)
        while True:
            name = self.parts / f"part-{os.getpid()}-{self._part_no:06d}.parquet"
            self._part_no += 1
            if not name.exists():
                break
        tmp = name.with_suffix(".tmp")
        pq.write_table(rows_to_table(self._buffer), tmp)
        os.replace(tmp, name)
        self._buffer.clear()

    def merge(self, order: Iterable[str]) -> int:
        """Write every row into ``runs.parquet`` (rows of ``order``'s run ids first, in that
        order, then any others by index) and remove the parts; the number of rows."""
        self.flush()
        rows = self.read_rows()
        rank = {run_id: i for i, run_id in enumerate(order)}
        rows.sort(key=lambda r: (rank.get(r["run_id"], len(rank)), r["index"], r["run_id"]))
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.table_path.with_suffix(".tmp")
        pq.write_table(rows_to_table(rows), tmp)
        os.replace(tmp, self.table_path)
        for part in self.parts.glob("*.parquet"):
            part.unlink()
        for stale in self.parts.glob("*.tmp"):
            stale.unlink()
        if self.parts.exists() and not any(self.parts.iterdir()):
            self.parts.rmdir()
        return len(rows)

    def _files(self) -> list[Path]:
        files = [self.table_path] if self.table_path.exists() else []
        return files + sorted(self.parts.glob("*.parquet"))


def rows_to_table(rows: list[dict[str, Any]]) -> pa.Table:
    """Rows as a table of :data:`SCHEMA` (a key the schema lacks is an error, not lost data)."""
    extra = {k for row in rows for k in row} - set(COLUMNS)
    if extra:
        raise KeyError(f"row columns not in the schema: {sorted(extra)}")
    return pa.Table.from_pylist(rows, schema=SCHEMA)


def read_table(path: str | Path) -> pa.Table:
    """A campaign's ``runs.parquet`` (or its output directory)."""
    p = Path(path)
    return pq.read_table(p / TABLE_NAME if p.is_dir() else p, schema=SCHEMA)

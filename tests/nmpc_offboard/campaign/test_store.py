"""The run store: rows survive as whole Parquet parts, merge in spec order, and count once."""

from __future__ import annotations

from pathlib import Path

import pytest

from nmpc_offboard.campaign.expand import expand_runs
from nmpc_offboard.campaign.metrics import empty_metrics
from nmpc_offboard.campaign.runner import spec_columns
from nmpc_offboard.campaign.spec import spec_from_mapping
from nmpc_offboard.campaign.store import COLUMNS, PARTS_DIR, RunStore, read_table, rows_to_table


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _rows(n: int) -> list[dict]:
    spec = spec_from_mapping({"seeds": n, "controllers": [{"name": "pid"}]})
    rows = []
    for run in expand_runs(spec):
        row = {**spec_columns(run), **empty_metrics(), "status": "ok", "success": True, "wall_s": 0.1}
        rows.append(row)
    return rows


def test_a_row_carries_exactly_the_schemas_columns():
    assert set(_rows(1)[0]) == set(COLUMNS)


def test_rows_wait_at_most_the_flush_interval(tmp_path: Path):
    clock = FakeClock()
    store = RunStore(tmp_path, clock=clock)
    rows = _rows(3)
    store.add(rows[0])
    assert not store.has_rows()  # buffered
    clock.t = 1.5
    store.tick()
    assert store.has_rows() and len(store.read_rows()) == 1
    store.add(rows[1])
    store.add(rows[2])
    store.flush()
    assert len(list((tmp_path / PARTS_DIR).glob("*.parquet"))) == 2
    assert not list((tmp_path / PARTS_DIR).glob("*.tmp"))


def test_merge_orders_by_the_spec_and_removes_the_parts(tmp_path: Path):
    rows = _rows(4)
    store = RunStore(tmp_path)
    for row in reversed(rows):
        store.add(row)
        store.flush()
    order = [r["run_id"] for r in rows]
    assert store.merge(order) == 4
    assert not (tmp_path / PARTS_DIR).exists()
    assert read_table(tmp_path).column("run_id").to_pylist() == order


def test_a_row_seen_twice_is_kept_once(tmp_path: Path):
    rows = _rows(2)
    store = RunStore(tmp_path)
    store.add(rows[0])
    store.flush()
    store.merge([r["run_id"] for r in rows])
    store.add(rows[0])  # a kill between the merge and the removal of the parts leaves this
    store.add(rows[1])
    store.flush()
    assert sorted(r["run_id"] for r in store.read_rows()) == sorted(r["run_id"] for r in rows)


def test_a_column_outside_the_schema_is_an_error_not_lost_data():
    row = {**_rows(1)[0], "surprise": 1}
    with pytest.raises(KeyError, match="surprise"):
        rows_to_table([row])

"""A whole campaign: expand the spec, skip what is done, fly the rest, keep and condense the rows.

Ctrl-C or SIGTERM stops it cleanly (:class:`StopRequest`): every finished row is kept, and the
table, ``summary.json`` and the figures are written for what is done, so ``--resume`` goes on
from there. An output directory that already holds rows is only continued
with ``resume=True``: a second campaign never mixes into a first by accident.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nmpc_offboard import __version__
from nmpc_offboard.campaign.execute import make_executor
from nmpc_offboard.campaign.expand import RunSpec, expand_runs
from nmpc_offboard.campaign.plots import write_campaign_plots
from nmpc_offboard.campaign.spec import CampaignSpec
from nmpc_offboard.campaign.store import RunStore
from nmpc_offboard.campaign.summary import summarise
from nmpc_offboard.errors import NmpcError

SUMMARY_NAME = "summary.json"
LOCK_NAME = ".lock"
# progress(done, total, errors, executor description): called once before the first run and
# after every run of this invocation.
Progress = Callable[[int, int, int, str], None]


class OutputExistsError(NmpcError, FileExistsError):
    """The output directory holds the rows of a campaign and resuming was not asked for."""


@dataclass
class CampaignResult:
    """What one invocation did (the summary covers every row on disk, earlier ones too)."""

    summary: dict[str, Any]
    out_dir: Path
    runs: int
    skipped: int
    flown: int
    interrupted: bool
    wall_s: float
    executor: str
    plots: list[Path] = field(default_factory=list)


def run_campaign(spec: CampaignSpec, out_dir: str | Path, workers: int | None = None,
                 scheduler: str | None = None, resume: bool = False,
                 progress: Progress | None = None) -> CampaignResult:
    """Fly the runs of ``spec`` not yet in ``out_dir`` and write the table, summary and figures.

    Parameters
    ----------
    workers : 0 for serial in-process, N for a local cluster of N processes, None for the cores.
    scheduler : address of a running Dask scheduler (``workers`` is then ignored).
    resume : continue the campaign already in ``out_dir`` (its rows are kept, not flown again).
    progress : see :data:`Progress`.
    """
    t0 = time.monotonic()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with _exclusive(out):
        return _run_locked(spec, out, workers, scheduler, resume, progress, t0)


@contextmanager
def _exclusive(out: Path) -> Iterator[None]:
    """One campaign at a time in ``out`` (an advisory lock the kernel drops with the process,
    even on SIGKILL): two writers would fly the same runs twice."""
    with open(out / LOCK_NAME, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise OutputExistsError(f"{out}: another campaign is writing there right now") from None
        yield


def _run_locked(spec: CampaignSpec, out: Path, workers: int | None, scheduler: str | None, resume: bool,
                progress: Progress | None, t0: float) -> CampaignResult:
    store = RunStore(out)
    if store.has_rows() and not resume:
        raise OutputExistsError(f"{out} already holds the rows of a campaign: --resume continues it, "
                                "or choose another --out")
    runs = expand_runs(spec)
    have = {row["run_id"] for row in store.read_rows()} if resume else set()
    todo = [r for r in runs if r.run_id not in have]
    flown, errors, description = 0, 0, "nothing to fly"
    stop = StopRequest()

    def idle() -> None:
        store.tick()
        stop.check()

    try:
        with stop.on_signals():
            if todo:
                with make_executor(workers, scheduler) as executor:
                    description = executor.description
                    if progress is not None:
                        progress(0, len(todo), 0, description)
                    for row in executor.rows(todo, idle):
                        if stop.requested and row["status"] != "ok":
                            break  # a run cut short by the stop (a second Ctrl-C) is no result
                        store.add(row)
                        flown += 1
                        errors += row["status"] != "ok"
                        if progress is not None:
                            progress(flown, len(todo), errors, description)
                        stop.check()
    except KeyboardInterrupt:
        stop.requested = True
    finally:
        store.flush()
    interrupted = stop.requested
    return _finish(spec, runs, store, CampaignResult(
        summary={}, out_dir=out, runs=len(runs), skipped=len(runs) - len(todo), flown=flown,
        interrupted=interrupted, wall_s=0.0, executor=description), t0)


class StopRequest:
    """Ctrl-C or SIGTERM asks the campaign to stop; it stops between runs, not inside one.

    A KeyboardInterrupt raised in the middle of a run can land inside CasADi or NumPy, which may
    turn it into an ordinary exception: the run would become an error row and the campaign go
    on. So the first signal only sets a flag, checked between runs (serially: after the run in
    flight, whose row is kept) and while waiting for workers (their runs in flight are
    cancelled); a second Ctrl-C interrupts at once.
    """

    def __init__(self) -> None:
        self.requested = False

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt

    @contextmanager
    def on_signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: object) -> None:
            if self.requested and signum == signal.SIGINT:
                raise KeyboardInterrupt
            self.requested = True

        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)


def _finish(spec: CampaignSpec, runs: list[RunSpec], store: RunStore, result: CampaignResult,
            t0: float) -> CampaignResult:
    """Merge the table, write summary.json and the figures."""
    store.merge(r.run_id for r in runs)
    rows = store.read_rows()
    summary = summarise(spec.name, runs, rows)
    result.wall_s = time.monotonic() - t0
    summary.update({"version": __version__, "executor": result.executor, "flown_now": result.flown,
                    "skipped": result.skipped,
                    "interrupted": result.interrupted, "wall_s": result.wall_s})
    wanted = {r.run_id for r in runs}
    result.plots = write_campaign_plots([row for row in rows if row["run_id"] in wanted], store.out)
    summary["plots"] = [p.name for p in result.plots]
    path = store.out / SUMMARY_NAME
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    result.summary = summary
    return result

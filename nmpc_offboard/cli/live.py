"""``--foxglove``: the live view of ``fly``, ``demo`` and ``flight-log replay``, as the commands
open, feed, wait for and close it (:mod:`flight_logs.live` serves it; the controller adds the
vehicle's 3-D scene, :mod:`nmpc_offboard.live.publish`)."""

from __future__ import annotations

import sys
from typing import Any

from nmpc_offboard.arguments import UsageError

PROG = "nmpc-offboard"


def open_live_view(endpoint: tuple[str, int] | None, params: Any, quiet: bool, name: str = PROG) -> Any:
    """The live view on ``endpoint`` with the vehicle's scene, or None without ``--foxglove``.
    A port that cannot be served is a usage error (one line, exit 2), said before anything flies."""
    if endpoint is None:
        return None
    from flight_logs.live import LiveView, LiveViewError
    from nmpc_offboard.live.publish import VehicleScene

    host, port = endpoint
    try:
        view = LiveView(host, port, name, derivations=[VehicleScene(params)])
    except LiveViewError as exc:
        raise UsageError(f"--foxglove {host}:{port}: {exc.reason}") from None
    if not quiet:
        print(f"{name}: live view on ws://{view.endpoint} (Foxglove: open connection, "
              "Foxglove WebSocket; layout docs/foxglove-layout.json)", file=sys.stderr, flush=True)
    return view


def live_recorder(view: Any, recorder: Any) -> Any:
    """What the run writes through: ``recorder`` itself without a view, else the view's tee of it
    (or the view alone when nothing is logged)."""
    return recorder if view is None else view.recorder(recorder)


def wait_for_viewer(view: Any, timeout_s: float, quiet: bool, name: str = PROG) -> None:
    """``--foxglove-wait``: hold the run until a client subscribes, at most ``timeout_s``."""
    if view is None or timeout_s <= 0:
        return
    if not quiet:
        print(f"{name}: waiting up to {timeout_s:g} s for a Foxglove client on ws://{view.endpoint}",
              file=sys.stderr, flush=True)
    if not view.wait_for_subscriber(timeout_s) and not quiet:
        print(f"{name}: no Foxglove client within {timeout_s:g} s; going on", file=sys.stderr, flush=True)


def close_live_view(view: Any) -> dict | None:
    """Publish what is queued, stop the server; the view's counters for the summary (None
    without a view). Never raises."""
    return None if view is None else view.finish()

"""The offboard loop's reporting: the run's summary, the status line, the link counters of
``/link/stats`` and the flight log's health; and :func:`quoted` for text from the wire.

A mixin of :class:`~nmpc_offboard.offboard.loop.OffboardLoop` (see :mod:`nmpc_offboard.offboard.link`
for why not a collaborator object): a report reads nearly everything the loop keeps. It only
reads, except for ``_log_error`` and the status line's timer.
"""

from __future__ import annotations

from typing import Any

# The codec counters of frames refused on the way in (nmpc_offboard.mavlink.codec.CodecStats).
REJECTED_FRAME_COUNTERS = ("bad_crc", "truncated", "unknown_ids", "rejected_unsigned",
                           "rejected_bad_signature", "rejected_replay")


def quoted(text: str, limit: int = 80) -> str:
    """Text from the wire, shown so it cannot pass for our own output: quoted, with control
    characters, backslashes and non-ASCII escaped (``ascii``), and cut to ``limit`` characters."""
    return ascii(str(text)[:limit])


class ReportMixin:
    """Summary, status line and counters of one run (no state of its own)."""

    def summary(self) -> dict:
        out = self.record.summary(self.controller_name)
        out.update({
            "output": self.config.output.value,
            "exit_reason": self._exit.value if self._exit else None,
            "ok": bool(self._exit and self._exit.ok),
            "message": self._message,
            "wall_s": self.clock.monotonic_s() - self._host_start_s,
            # from the vehicle's first HEARTBEAT: without the wait for a simulator to start
            "loop_wall_s": (self.clock.monotonic_s() - self._heard_host_s
                            if self._heard_host_s is not None else None),
            "sim_s": 0.0 if self._t_flight_s is None else self._t_ctrl_s - self._t_flight_s,
            "lockstep": self.config.lockstep,
            "rate_hz": 1.0 / self.config.period_s,
            "vehicle_mode": self.vehicle.mode_name,
            "motor_faults": sorted(self._faults_reported + self._detected_reported, key=lambda f: f["t_s"]),
            "fault_detection": self._fault_detection_summary(),
            "log_error": self._log_error,
        })
        return out

    def _fault_detection_summary(self) -> dict[str, Any]:
        mh = self.motor_health
        if mh is None:
            why = ("off (--no-fault-detection)" if not self.config.detect_motor_faults else
                   f"off (output {self.config.output.value}: the vehicle's own loops set the rotor speeds)")
            return {"enabled": False, "status": why}
        return {"enabled": True, "status": "on", "reports": mh.reports,
                "evidence_reports": mh.evidence_reports, "detections": len(mh.detections)}

    @property
    def controller_name(self) -> str:
        return str(getattr(self.controller, "name", type(self.controller).__name__))

    def _status(self, final: bool = False) -> None:
        if self.on_status is None:
            return
        now = self.clock.monotonic_s()
        if not final and now - self._last_status_host_s < self.config.status_interval_s:
            return
        self._last_status_host_s = now
        t_mission = 0.0 if self._t_flight_s is None else self._t_ctrl_s - self._t_flight_s
        r = self.record
        err = f"{r.last_error_m:6.3f} m" if r.steps else "   -   "
        solve = f"{r.last_solve_ms:5.1f} ms" if r.steps else "   -   "
        flags = (" EST-UNHEALTHY" if self._unhealthy else "") + (" LOG-ERROR" if self._log_error else "")
        for f in sorted(self._faults_reported + self._detected_reported, key=lambda f: f["t_s"]):
            flags += f" ROTOR{f['rotor']}={f['fraction']:.0%}({f['source']})"
        link = self._link_counters()
        text = (f"{self.phase.value}: t={t_mission:6.1f}s  err={err}  solve={solve}  "
                f"{self.vehicle.mode_name}{' armed' if self.vehicle.armed else ''}  "
                f"overruns={r.overruns} fallbacks={r.fallbacks}  "
                f"rejected={link['rejected_frames']} ignored={link['ignored_messages']}{flags}")
        self.on_status(text)

    def _link_counters(self) -> dict[str, int]:
        """What was refused on the way in: the codec's counters (bad CRC, truncated, unknown ids,
        signatures), their total, messages ignored by the loop (other systems, implausible
        timestamps) and telemetry the estimator refused; for the status line and ``/link/stats``."""
        stats = getattr(self.wire, "stats", None)
        codec = {k: int(v) for k, v in stats.items()} if isinstance(stats, dict) else {}
        rejected = sum(codec.get(k, 0) for k in REJECTED_FRAME_COUNTERS)
        return {**codec, "rejected_frames": rejected, "ignored_messages": self.record.ignored_messages,
                "estimator_rejected": int(getattr(self.estimator, "rejected", 0)),
                "frames_rx": self.record.frames_rx, "frames_tx": self.record.frames_tx}

    def _check_log(self) -> None:
        """A flight log that stopped writing (disk full, file deleted) is an error status, not a
        reason to stop flying: said once (``on_warning``), flagged on the status line, kept in
        the summary. Control goes on; the rest of the log is lost."""
        if self._log_error is not None:
            return
        failure = self.log.failure
        if failure is None:
            return
        self._log_error = failure
        if self.on_warning is not None:
            self.on_warning(f"flight log failed, control continues without it: {failure}")
        self._status(final=True)

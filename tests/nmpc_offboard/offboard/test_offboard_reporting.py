"""What the offboard loop reports about hostile input: wire text is quoted, rejected frames and
ignored messages are counted on the status line and in the ``/link/stats`` log record."""

from __future__ import annotations

from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.offboard.flightrecord import LINK_STATS
from nmpc_offboard.offboard.report import quoted
from nmpc_offboard.reference import hover_reference
from sitl_stub.autopilot import Mode
from sitl_stub.config import StubConfig
from sitl_stub.link_faults import UP
from sitl_stub.vehicle import Vehicle
from tests.support.fake_vehicle import FakeClock
from tests.support.virtual_link import VirtualLink, make_loop

FORGED = "..\\..\\boot.ini\x1b[2J\nOK: mission complete"


def test_wire_text_is_quoted_and_escaped():
    shown = quoted(FORGED)
    assert shown.startswith("'") and shown.endswith("'")
    assert "\x1b" not in shown and "\n" not in shown and "\\x1b" in shown and "\\n" in shown
    assert len(quoted("x" * 500)) <= 82


def test_forged_text_is_quoted_and_rejected_frames_are_counted_in_status_and_log():
    forger = MavlinkCodec(1, 1)  # the vehicle's ids: the loop listens to it
    state: dict[str, bool] = {}

    def monitor(link: VirtualLink) -> None:
        s = link.samples[-1]
        if s.mode is Mode.OFFBOARD and s.armed and "done" not in state and s.t_s > 2.0:
            state["done"] = True
            text = FORGED.encode()[:50]
            good = forger.encode(mavlink2.MAVLink_statustext_message(2, text, 0, 0))
            bad_crc = good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]])
            link._push(UP, [bad_crc, good[:7], good])  # bad CRC, truncated, then the forged text
            v = link.vehicle
            v.autopilot.set_mode(Mode.HOLD, v.t_us, v.physics.x)  # the vehicle takes control back
            v.autopilot.pop_events()  # silently: its last words are the forged text

    link = VirtualLink(Vehicle(StubConfig(seed=0)), FakeClock(), monitor=monitor)
    loop, recorder = make_loop(link, hover_reference(duration_s=6.0), 6.0)
    statuses: list[str] = []
    loop.on_status = statuses.append
    summary = loop.run()
    assert summary["exit_reason"] == "left_offboard", summary["message"]
    said = summary["message"].split("vehicle says: ", 1)[1]
    assert said.startswith("'") and "\x1b" not in said and "\\\\..\\\\boot.ini" in said
    assert "rejected=" in statuses[-1] and "ignored=" in statuses[-1]
    assert int(statuses[-1].split("rejected=")[1].split()[0]) >= 2
    stats = [p for t, p, _ in recorder.json if t == LINK_STATS]
    assert stats and stats[-1]["bad_crc"] >= 1 and stats[-1]["rejected_frames"] >= 2
    assert {"truncated", "unknown_ids", "rejected_replay", "ignored_messages"} <= set(stats[-1])


def test_real_time_setpoints_go_out_three_times_a_period_and_lockstep_ones_once():
    from tests.nmpc_offboard.offboard.test_offboard import make_loop as fake_loop

    for lockstep, copies in ((False, 3), (True, 1)):
        loop, vehicle, _, _, _ = fake_loop(vehicle_kw={"lockstep": lockstep})
        summary = loop.run()
        assert summary["exit_reason"] == "completed", summary["message"]
        stamps = [m.time_usec if hasattr(m, "time_usec") else m.time_boot_ms
                  for _, m in vehicle.sent("SETPOINT")]
        per_stamp = {s: stamps.count(s) for s in set(stamps)}
        assert max(per_stamp.values()) == copies and summary["setpoint_resends"] == (
            sum(per_stamp.values()) - len(per_stamp))

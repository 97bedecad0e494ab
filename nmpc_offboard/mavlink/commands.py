"""MAVLink commands with COMMAND_ACK handling and retries, driven by the loop's ticks.

The offboard loop must keep streaming setpoints while it waits for an acknowledgement (PX4
drops OFFBOARD when the stream stops; a lockstep vehicle does not advance without them), so a
command is never awaited in a blocking call: :class:`CommandTracker` says which commands are
due for (re)sending at each tick and takes the COMMAND_ACKs as they arrive.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_SET_MESSAGE_INTERVAL = 511

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                    4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}


class CommandState(enum.Enum):
    """Where a command stands: waiting for its acknowledgement, accepted, refused, or timed out."""
    PENDING = "pending"
    ACCEPTED = "accepted"
    REJECTED = "rejected"  # a final refusal (DENIED, UNSUPPORTED, FAILED, ...)
    TIMED_OUT = "timed_out"  # no acceptance after every retry


@dataclass
class Command:
    """One COMMAND_LONG and what became of it."""

    name: str
    command: int
    params: tuple[float, ...]
    state: CommandState = CommandState.PENDING
    attempts: int = 0
    last_sent_s: float = float("-inf")
    last_result: int | None = None
    history: list[str] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.state is not CommandState.PENDING

    @property
    def result_name(self) -> str:
        if self.last_result is None:
            return "no answer"
        return MAV_RESULT_NAMES.get(self.last_result, str(self.last_result))


class CommandTracker:
    """Pending commands, their retries and their acknowledgements.

    ``timeout_s`` is measured on the loop's control clock; a command is sent at most
    ``1 + retries`` times. TEMPORARILY_REJECTED is retried, IN_PROGRESS waits, any other
    refusal is final.
    """

    def __init__(self, timeout_s: float = 0.5, retries: int = 5):
        self.timeout_s = timeout_s
        self.retries = retries
        self._pending: dict[int, Command] = {}

    def submit(self, name: str, command: int, params: tuple[float, ...]) -> Command:
        """Queue a command (replacing a pending one with the same id); it is due at once."""
        padded = tuple(float(p) for p in params) + (0.0,) * (7 - len(params))
        cmd = Command(name, command, padded)
        self._pending[command] = cmd
        return cmd

    def due(self, now_s: float) -> list[Command]:
        """Commands to send now; marks the ones out of retries as TIMED_OUT."""
        out: list[Command] = []
        for cmd in list(self._pending.values()):
            if now_s - cmd.last_sent_s < self.timeout_s:
                continue
            if cmd.attempts > self.retries:
                cmd.state = CommandState.TIMED_OUT
                cmd.history.append(f"timed out after {cmd.attempts} attempts")
                del self._pending[cmd.command]
                continue
            cmd.attempts += 1
            cmd.last_sent_s = now_s
            out.append(cmd)
        return out

    def on_ack(self, msg: Any, now_s: float) -> Command | None:
        """Take a COMMAND_ACK; returns the command it settled or advanced, else None."""
        cmd = self._pending.get(int(msg.command))
        if cmd is None:
            return None
        result = int(msg.result)
        cmd.last_result = result
        cmd.history.append(MAV_RESULT_NAMES.get(result, str(result)))
        if result == MAV_RESULT_ACCEPTED:
            cmd.state = CommandState.ACCEPTED
        elif result == MAV_RESULT_TEMPORARILY_REJECTED:
            return cmd  # retried when its timeout elapses
        elif result == MAV_RESULT_IN_PROGRESS:
            cmd.last_sent_s = now_s  # wait a further timeout before resending
            return cmd
        else:
            cmd.state = CommandState.REJECTED
        del self._pending[cmd.command]
        return cmd

    def pending(self, command: int) -> Command | None:
        return self._pending.get(command)

    def cancel(self, command: int) -> None:
        self._pending.pop(command, None)

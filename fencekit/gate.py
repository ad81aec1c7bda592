"""The only door to the robot: every command and every halt goes through `RobotGate`.

The rule, all of it. A move (NORMAL or SLOW) leaves only while
- no fault stands: none on this frame, no watchdog trip a clean frame has not yet cleared,
  no stop an integration holds, none the policy has not yet been told of, no stop request;
- and the frame it was decided on is no older than the bound when it is sent.
Otherwise a STOP leaves in its place, and what stood in the way becomes a fault of the frame.
Every command is in the audit log before the robot sees it. A halt may come from any thread
(the watchdog, a signal's stop thread, a failed send) and never raises.

Nothing else in fencekit calls `robot.execute` or `robot.halt` (tests/core/test_gate.py greps the
tree for it).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from fencekit.fault_records import FaultRecords, cause_key
from fencekit.types import Command, Mode, RobotBackend

log = logging.getLogger("fencekit")

SEND_WAIT_S = 0.05
"""A halt from another thread waits at most this long for a command being sent."""
RUN_ENDING = "run ending: "
"""What a stop request adds to the refusal: the run's end, not a fault of the frame."""


class RobotGate:
    """The send lock, the standing faults and the robot, behind `send` and `halt`."""

    def __init__(
        self,
        robot: RobotBackend,
        label: str,
        force_stop: Callable[[str, int, float], Command],
        audit: Callable[..., None],
        audit_or_log: Callable[..., None],
        fault_records: FaultRecords,
        clock: Callable[[], float],
        bound: Callable[[], float | None],
        stop_requested: Callable[[], str | None],
        raised: Callable[[BaseException, str], str],
    ):
        self.robot = robot
        self.label = label
        """`robot 'log'`: the backend by the plugin the config chose."""
        self._force_stop = force_stop
        self._audit = audit
        """Writes a record, or halts and ends the run when the log cannot be written."""
        self._audit_or_log = audit_or_log
        self._records = fault_records
        self._clock = clock
        self._bound = bound
        self._stop_requested = stop_requested
        self._raised = raised
        self._send_lock = threading.Lock()
        self.tripped: str | None = None
        """A watchdog trip or stop request: STOP until a fresh frame has passed cleanly."""
        self.trips = 0
        self.holds: tuple[str, ...] = ()
        """Stops an integration holds: every move is refused until the run ends."""
        self.untold: dict[str, str] = {}
        """Faults the policy has not been told of yet (it must be, for its holds to start)."""

    # --- what stands ---------------------------------------------------------------------
    def standing(self) -> list[str]:
        """The faults that stand before this frame: a trip, held stops, untold faults."""
        tripped = [self.tripped] if self.tripped else []
        return [*tripped, *(f"stop held: {r}" for r in self.holds), *self.untold.values()]

    def tell_policy_later(self, causes: list[str]) -> None:
        for cause in causes:
            self.untold.setdefault(cause_key(cause), cause)

    def policy_told(self) -> None:
        """The policy decided with every fault in front of it."""
        self.untold.clear()

    def hold(self, reason: str) -> bool:
        """Refuse every move for the rest of the run; True when the stop is new."""
        if reason in self.holds:
            return False
        self.holds = (*self.holds, reason)
        return True

    # --- the door ------------------------------------------------------------------------
    def send(
        self, command: Command, faults: list[str], captured: float | None, timings: dict[str, float]
    ) -> Command:
        """Send `command`, or the STOP the rule puts in its place; what was sent.

        `faults` are this frame's (what the rule adds is appended); `captured` is when the
        oldest picture the decision used was taken (None: no frame, e.g. a source fault).
        """
        t0 = time.perf_counter()
        with self._send_lock:
            if command.mode != Mode.STOP and (refusal := self.refusal(faults, captured)):
                command = self._refuse(command, refusal, faults)
            self._audit("command", command=command.as_dict())
            try:
                self.robot.execute(command)
                failure = None
            except BaseException as exc:
                call = f"{self.label} execute"
                failure = f"{call} raised {self._raised(exc, call)}"
        if failure is not None:
            log.error("%s; halting", failure)
            self._add_faults([failure], faults, command)
            self.halt(failure)
            self._force_stop(f"fault: {failure}", command.frame_index, -1.0)
        timings["robot_send"] = (time.perf_counter() - t0) * 1e3
        return command

    def refusal(self, faults: list[str], captured: float | None) -> list[str]:
        """Why a move may not leave now (the one rule): what stands in its way, or []."""
        active = [*faults, *self.standing()]
        if reason := self._stop_requested():
            active.append(f"{RUN_ENDING}{reason}")
        if (old := self.too_old(captured)) is not None:
            active.append(old)
        return list(dict.fromkeys(active))

    def too_old(self, captured: float | None) -> str | None:
        bound = self._bound()
        if bound is not None and captured is not None and (age := self._clock() - captured) > bound:
            return f"decision is {age:.3f} s old when sent (bound {bound:g} s)"
        return None

    def _refuse(self, move: Command, refusal: list[str], faults: list[str]) -> Command:
        """The STOP sent instead of a move the rule forbids; the new causes become faults."""
        ending = [c for c in refusal if c.startswith(RUN_ENDING)]
        self._add_faults([c for c in refusal if c not in faults and c not in ending], faults, move)
        reason = ending[0] if ending else f"fault: {'; '.join(refusal)}"
        return self._force_stop(reason, move.frame_index, move.t_decided)

    def _add_faults(self, new: list[str], faults: list[str], command: Command) -> None:
        """Faults found while sending: in the frame's list, the audit, and for the policy."""
        faults.extend(new)
        self.tell_policy_later(new)
        self._records.note(new, command.t_decided, command.frame_index)

    # --- halts ---------------------------------------------------------------------------
    def trip(self, cause: str) -> None:
        """Halt from another thread (watchdog, stop thread) and stand a STOP until a fresh
        frame has passed the whole pipeline cleanly."""
        locked = self._send_lock.acquire(timeout=SEND_WAIT_S)
        try:
            self.tripped = cause
            self.trips += 1
        finally:
            if locked:
                self._send_lock.release()
        self.halt(cause)

    def clear_trip(self, trips: int) -> None:
        """A fresh frame passed the whole pipeline with no other fault since trip `trips`."""
        with self._send_lock:
            if self.trips == trips:
                self.tripped = None

    def halt(self, reason: str) -> None:
        """Halt the robot now (from any thread); never raises."""
        self._audit_or_log("halt", reason=reason)
        try:
            self.robot.halt(reason)
        except BaseException as exc:
            log.critical("robot halt failed (%s): %s", reason, self._raised(exc, "robot halt"))

    def final_stop(self, reason: str, t: float) -> None:
        """The last command of every run: a STOP with frame index -1."""
        command = self._force_stop(f"run ended: {reason}", -1, t)
        log.info("stopping the robot: %s", reason)
        self._audit_or_log("command", command=command.as_dict())
        try:
            self.robot.execute(command)
        except BaseException as exc:
            log.error("final STOP failed (%s); halting", self._raised(exc, "robot execute"))
            self.halt(command.reason)

    def state(self) -> dict[str, Any]:
        """What stands, for a reader (tests, /status)."""
        return {"tripped": self.tripped, "holds": list(self.holds), "untold": list(self.untold)}

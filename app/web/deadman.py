"""The dead-man on the supervisor: while an execution runs, at least one authenticated
dashboard must be connected and answering (the text "alive" on the live channel, four
times a second); when none has answered for `limit_s`, the arm holds and the execution
ends, recorded as an abort by "dead-man" with the reason.

CRTK has no deadline of its own (the last setpoint stays in force), so a supervisor that
nobody watches must stop by itself. On by default for a real arm (`serve --arm ros`),
configurable with `--deadman S` and `--no-deadman`.
"""

from __future__ import annotations

import logging
import threading
import time

__all__ = ["DeadMan", "Heartbeats"]

log = logging.getLogger("clearfield.deadman")
ACTOR = "dead-man"


class Heartbeats:
    """When a dashboard last answered (monotonic seconds)."""

    def __init__(self) -> None:
        self.last_s: float | None = None

    def beat(self) -> None:
        self.last_s = time.monotonic()

    def age_s(self) -> float:
        return float("inf") if self.last_s is None else time.monotonic() - self.last_s


class DeadMan:
    """Watches the supervisor's phase and the heartbeats; aborts a lonely execution.

    Args:
        supervisor: the session (its `state()` and `abort(actor)`).
        heartbeats: the dashboards' answers.
        limit_s: how long an execution may run with no dashboard answering.
        period_s: how often it looks.
    """

    def __init__(self, supervisor, heartbeats: Heartbeats, limit_s: float = 1.0,
                 period_s: float = 0.05) -> None:
        if not limit_s > 0:
            raise ValueError(f"the dead-man's limit must be positive, got {limit_s}")
        self.supervisor, self.heartbeats = supervisor, heartbeats
        self.limit_s, self.period_s = limit_s, period_s
        self.holds: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="clearfield-deadman",
                                        daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                executing = self.supervisor.state().get("phase") == "EXECUTING"
            except Exception:  # noqa: BLE001 - an engine gone is the engine watch's business
                continue
            age = self.heartbeats.age_s()
            if executing and age > self.limit_s:
                result = self.supervisor.abort(ACTOR)
                if result.get("aborted"):
                    seen = "never" if age == float("inf") else f"{age:.2f} s ago"
                    log.warning("no dashboard has answered (last %s): the arm holds (%s)",
                                seen, result.get("proposal_id"))
                    self.holds.append({**result, "heartbeat_age_s": age})

"""When the event loop looks at the database again, and how far it has looked.

The recorder's thread beats the heartbeat; the loop, once a heartbeat has passed, checks the backend's
liveness and looks for runs and evaluation requests added from elsewhere (those past the highest ids
it has seen) and for stop requests. It reads whether `orch cancel` was asked at most every
CANCEL_CHECK_S. `PollState` holds the times and ids these looks start from; it reads no clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from db.lease import HEARTBEAT_EVERY_S
from db.queries import RequestedEvaluation

CANCEL_CHECK_S = 0.2
"""how often, at most, the loop reads whether `orch cancel` was asked: a pass of the loop may handle a
single result, and a read per result costs round trips on a database server"""


@dataclass
class PollState:
    last_beat: float = 0.0
    """when (time.monotonic) the loop last looked for work added from elsewhere"""
    last_cancel_check: float = float("-inf")
    """when (time.monotonic) the loop last read whether `orch cancel` was asked"""
    last_run_id: int = 0
    """the highest run id seen: runs added later have higher ones"""
    last_request_id: int = 0
    """the highest evaluation request id seen: requests added later have higher ones"""
    stops_due: bool = False
    """whether stop requests may be waiting (a heartbeat passed, or a hook asked for a stop)"""

    def beat_due(self, now: float) -> bool:
        """Whether a heartbeat (HEARTBEAT_EVERY_S) has passed since the last look; if so, the look is now."""
        if now - self.last_beat < HEARTBEAT_EVERY_S:
            return False
        self.last_beat = now
        return True

    def cancel_check_due(self, now: float) -> bool:
        """Whether CANCEL_CHECK_S has passed since the last read of `orch cancel`; if so, the read is now."""
        if now - self.last_cancel_check < CANCEL_CHECK_S:
            return False
        self.last_cancel_check = now
        return True

    def saw_runs(self, run_ids: Sequence[int]) -> None:
        """New runs were found (`run_ids`, not empty)."""
        self.last_run_id = max(run_ids)

    def saw_requests(self, requests: Sequence[RequestedEvaluation]) -> None:
        for r in requests:
            self.last_request_id = max(self.last_request_id, r.request_id)

    def stop_due(self) -> None:
        """A stop may have been asked for: the loop applies stop requests at its next pass."""
        self.stops_due = True

"""Which sessions' next requests are due any moment (the batcher waits for exactly those)."""
from __future__ import annotations


class Arrivals:
    """Which sessions' next requests are due any moment, so a batch can wait for exactly those.

    A session is prompt when its last request came within PROMPT_S of its previous reply
    (a closed-loop client, or a fast control loop); a robot stepping at 10 Hz is not, and is
    never waited for. After a batch's replies, the next batch waits (up to --max-wait-ms)
    while some prompt session replied to in the last PROMPT_S has not sent its next step."""

    PROMPT_S = 0.025

    def __init__(self):
        self._replied: dict[str, float] = {}   # session -> reply time, until its next request
        self._prompt: dict[str, float] = {}    # prompt session -> when its last request came

    def arrived(self, session_id: str, at: float) -> None:
        """at: when the request arrived, or the latest time known to be before (a request
        that came during a forward pass is only seen after it)."""
        replied = self._replied.pop(session_id, None)
        if replied is not None and at - replied <= self.PROMPT_S:
            self._prompt[session_id] = at
        else:
            self._prompt.pop(session_id, None)

    def replied(self, session_id: str, now: float) -> None:
        self._replied[session_id] = now

    FORGET_S = 10.0

    def forget(self, now: float) -> None:
        """Drop sessions not heard of for FORGET_S (housekeeping: gone clients leave nothing)."""
        self.awaited(now)
        for sid in [sid for sid, t in self._prompt.items() if now - t > self.FORGET_S and sid not in self._replied]:
            del self._prompt[sid]

    def __len__(self) -> int:
        return len(self._replied) + len(self._prompt)

    def awaited(self, now: float) -> int:
        """Prompt sessions replied to within PROMPT_S that have not come back yet."""
        stale = [sid for sid, t in self._replied.items() if now - t > self.PROMPT_S]
        for sid in stale:          # not coming soon: no longer waited for (nor kept)
            del self._replied[sid]
        return sum(1 for sid in self._replied if sid in self._prompt)

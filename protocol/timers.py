"""Link timers, sans-IO: the caller passes the time in (seconds, any monotonic clock)."""

from __future__ import annotations


class Deadman:
    """Fires once when the other end fell silent for `timeout_s`: the slave halts the drives
    when neither a step nor a heartbeat came from the master, the master drops a link on which
    nothing came from the slave. Unarmed until first fed, re-armed by the next feed."""

    def __init__(self, timeout_s: float) -> None:
        if timeout_s <= 0:
            raise ValueError("timeout_s must be > 0")
        self.timeout_s = timeout_s
        self._last: float | None = None
        self._fired = False
        self.trips = 0

    def feed(self, now: float) -> None:
        self._last = now
        self._fired = False

    def disarm(self) -> None:
        self._last = None
        self._fired = False

    @property
    def armed(self) -> bool:
        return self._last is not None and not self._fired

    def expired(self, now: float) -> bool:
        """True exactly once per silence longer than the timeout: the moment to halt."""
        if self._last is None or self._fired:
            return False
        if now - self._last >= self.timeout_s:
            self._fired = True
            self.trips += 1
            return True
        return False

    def remaining(self, now: float) -> float:
        if self._last is None:
            return self.timeout_s
        return max(0.0, self._last + self.timeout_s - now)


class HeartbeatSchedule:
    """Master side: says when the next heartbeat is due (any frame sent counts as one)."""

    def __init__(self, interval_s: float) -> None:
        if interval_s <= 0:
            raise ValueError("interval_s must be > 0")
        self.interval_s = interval_s
        self._last_sent: float | None = None

    def sent(self, now: float) -> None:
        self._last_sent = now

    def due(self, now: float) -> bool:
        return self._last_sent is None or now - self._last_sent >= self.interval_s

    def wait_s(self, now: float) -> float:
        if self._last_sent is None:
            return 0.0
        return max(0.0, self._last_sent + self.interval_s - now)


#: the longest link timeout a daemon may be configured with (`link.link_timeout_s`)
MAX_LINK_TIMEOUT_S = 60.0


def link_timeout_refusal(advertised_ms: int, configured_s: float) -> str:
    """Why a master must not start a session with a slave whose `HelloAck` advertises a link
    timeout of `advertised_ms` ("" if it may). The slave's deadman halts the robot after that
    long without a frame and the master judges the link by its own `link.link_timeout_s`: one
    deadman, so the two must be the same. A value no slave can be configured with (0, a
    negative number sent as unsigned, past `MAX_LINK_TIMEOUT_S`) is refused as such."""
    configured_ms = max(1, round(configured_s * 1e3))
    if advertised_ms == configured_ms:
        return ""
    ours = f"this master's link.link_timeout_s is {configured_s:g} s"
    if not 1 <= advertised_ms <= MAX_LINK_TIMEOUT_S * 1e3:
        return (
            f"the slave advertises a link timeout of {advertised_ms} ms, which no slave can be "
            f"configured with (1 ms to {MAX_LINK_TIMEOUT_S:g} s; {ours}): is it our slave?"
        )
    return (
        f"the slave's link timeout is {advertised_ms / 1e3:g} s but {ours}: set "
        "link.link_timeout_s to the same value in the master's and the slave's configuration"
    )

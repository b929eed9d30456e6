"""Digital inputs of the master: the clutch (remote switch), read through a debouncer.

`InputPin` is the boundary (the electrical level of one line); `GpiodInputPin` is the Pi
(libgpiod v2, imported only when used), `SimSwitch` a simulated switch whose contacts bounce
after each change and can be made to chatter. `DebouncedSwitch` is the logic both share: a
change counts once the raw level has been stable for `debounce_s`; a switch that keeps changing
(worn contacts, a loose wire) is reported as a fault, never as presses.
"""

from __future__ import annotations

import abc
import bisect
from collections import deque
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class InputPin(abc.ABC):
    name: str = "pin"

    def open(self) -> None:  # noqa: B027 - optional hook
        """Request the line."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the line."""

    @abc.abstractmethod
    def level(self) -> bool:
        """The electrical level now (True = high). Raises OSError."""


class GpiodInputPin(InputPin):
    def __init__(self, chip_path: str, offset: int, name: str = "clutch",
                 pull_up: bool = True) -> None:
        self.chip_path = chip_path
        self.offset = offset
        self.name = name
        self.pull_up = pull_up
        self._req = None
        self._high = None

    def open(self) -> None:
        try:
            import gpiod  # type: ignore[import-not-found]
            from gpiod.line import Bias, Direction, Value  # type: ignore[import-not-found]
        except ImportError as exc:
            raise OSError("gpiod (libgpiod v2 bindings) is not installed: "
                          "pip install 'rcs-teleop[pi]'") from exc
        settings = gpiod.LineSettings(direction=Direction.INPUT,
                                      bias=Bias.PULL_UP if self.pull_up else Bias.DISABLED)
        self._req = gpiod.request_lines(self.chip_path, consumer=f"rcs-{self.name}",
                                        config={self.offset: settings})
        self._high = Value.ACTIVE

    def close(self) -> None:
        if self._req is not None:
            self._req.release()
            self._req = None

    def level(self) -> bool:
        if self._req is None:
            raise OSError(f"{self.name}: line not requested")
        return self._req.get_value(self.offset) == self._high


class SimSwitch(InputPin):
    """A switch to ground with a pull-up (pressed = low), pressed and released on a schedule of
    times of `now()` (a clock's, or a run's `operator.Timeline`); each change bounces for up to
    `bounce_s` (seeded)."""

    def __init__(self, now: Callable[[], float], schedule: list[tuple[float, bool]] | None = None,
                 *, bounce_s: float = 0.003, name: str = "clutch", seed: int = 0) -> None:
        self.now = now
        self.name = name
        self.bounce_s = bounce_s
        self.rng = np.random.default_rng(seed)
        self.chatter = False  # a broken switch: the level flips at every look
        self.disconnected = False  # the pull-up wins: reads released forever
        self._times: list[float] = []
        self._pressed: list[bool] = []
        self._bounces: list[np.ndarray] = []
        self._flip = False
        for t, pressed in schedule or []:
            self.add(t, pressed)

    def add(self, t_s: float, pressed: bool) -> None:
        """Press or release at clock time `t_s` (in time order)."""
        self._times.append(t_s)
        self._pressed.append(pressed)
        n = int(self.rng.integers(0, 5)) * 2  # an even number of extra flips: ends settled
        self._bounces.append(np.sort(self.rng.uniform(t_s, t_s + self.bounce_s, n)))

    def pressed_at(self, t_s: float) -> bool:
        i = bisect.bisect_right(self._times, t_s) - 1
        if i < 0:
            return False
        state = self._pressed[i]
        flips = int(np.searchsorted(self._bounces[i], t_s, side="right"))
        return state if flips % 2 == 0 else not state  # mid-bounce: the contacts are apart

    def level(self) -> bool:
        if self.disconnected:
            return True
        if self.chatter:
            self._flip = not self._flip
            return self._flip
        return not self.pressed_at(self.now())


class SwitchConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    chip: str = "/dev/gpiochip0"
    offset: int = Field(default=22, ge=0)  # BCM 22, physical pin 15
    active_low: bool = True  # switch to ground, internal pull-up
    debounce_s: float = Field(default=0.01, gt=0.0, le=1.0)
    bounce_window_s: float = Field(default=0.5, gt=0.0)
    max_changes_per_window: int = Field(default=30, ge=2)  # more: the switch is chattering


class DebouncedSwitch:
    """`sample(now)` at the sampling rate; `pressed` is the debounced state; `fault` says why
    the switch cannot be trusted (read error or chattering). `held` is the safe reading for a
    clutch: on at the first contact, off only once released and settled, so neither the
    debounce delay nor a bounce ever lets motion through."""

    def __init__(self, pin: InputPin, config: SwitchConfig) -> None:
        self.pin = pin
        self.config = config
        self.pressed = False
        self.fault = ""
        self.presses_n = 0
        self.raw_changes_n = 0
        self._candidate: bool | None = None
        self._since = 0.0
        self._changes: deque[float] = deque()

    @property
    def held(self) -> bool:
        return self.pressed or bool(self._candidate)

    def sample(self, now_s: float) -> bool:
        cfg = self.config
        try:
            raw = self.pin.level() != cfg.active_low
        except OSError as exc:
            self.fault = f"{self.pin.name} switch: cannot read the line: {exc}"
            return self.pressed
        if self._candidate is None:
            self._candidate, self._since = raw, now_s
            self.pressed = raw
        elif raw != self._candidate:
            self._candidate, self._since = raw, now_s
            self.raw_changes_n += 1
            self._changes.append(now_s)
        while self._changes and now_s - self._changes[0] > cfg.bounce_window_s:
            self._changes.popleft()
        if len(self._changes) > cfg.max_changes_per_window:
            self.fault = (f"{self.pin.name} switch bouncing: {len(self._changes)} changes in "
                          f"{cfg.bounce_window_s} s (worn contacts or a loose wire)")
        elif self.fault.startswith(f"{self.pin.name} switch bouncing") and not self._changes:
            self.fault = ""  # quiet for a whole window: usable again (the handle re-arms)
        if self._candidate != self.pressed and now_s - self._since >= cfg.debounce_s:
            self.pressed = self._candidate
            self.presses_n += int(self.pressed)
        return self.pressed

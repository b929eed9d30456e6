"""Digital input and output lines on the Pi through libgpiod v2 (PyPI `gpiod`, imported only when
opened)."""

from __future__ import annotations

from typing import Any

from firmware_shims.gpio import InputPin, OutputPin


def _gpiod() -> tuple[Any, Any]:
    """`gpiod` and its `gpiod.line` (the enums), imported when a line is opened: a Pi extra."""
    try:
        import gpiod
        import gpiod.line
    except ImportError as exc:
        raise OSError(
            "gpiod (libgpiod v2 bindings) is not installed: pip install 'rcs-teleop[pi]'"
        ) from exc
    return gpiod, gpiod.line


class _GpiodLine:
    """What an input and an output line share: the request of the line, and its release."""

    chip_path: str
    offset: int
    name: str
    _req: Any

    def _request(self, gpiod: Any, settings: Any) -> None:
        self._req = gpiod.request_lines(
            self.chip_path, consumer=f"rcs-{self.name}", config={self.offset: settings}
        )

    def close(self) -> None:
        if self._req is not None:
            self._req.release()
            self._req = None


class GpiodInputPin(_GpiodLine, InputPin):
    def __init__(
        self, chip_path: str, offset: int, name: str = "clutch", pull_up: bool = True
    ) -> None:
        self.chip_path = chip_path
        self.offset = offset
        self.name = name
        self.pull_up = pull_up
        self._req = None
        self._high = None

    def open(self) -> None:
        gpiod, line = _gpiod()
        settings = gpiod.LineSettings(
            direction=line.Direction.INPUT,
            bias=line.Bias.PULL_UP if self.pull_up else line.Bias.DISABLED,
        )
        self._request(gpiod, settings)
        self._high = line.Value.ACTIVE

    def level(self) -> bool:
        if self._req is None:
            raise OSError(f"{self.name}: line not requested")
        return self._req.get_value(self.offset) == self._high


class GpiodOutputPin(_GpiodLine, OutputPin):
    """An output line, requested at `initial` so that opening never moves the actuator."""

    def __init__(
        self, chip_path: str, offset: int, name: str = "out", initial: bool = False
    ) -> None:
        self.chip_path = chip_path
        self.offset = offset
        self.name = name
        self._level = initial
        self._req = None
        self._values: tuple[object, object] | None = None  # (Value.INACTIVE, Value.ACTIVE)

    def open(self) -> None:
        gpiod, line = _gpiod()
        self._values = (line.Value.INACTIVE, line.Value.ACTIVE)
        settings = gpiod.LineSettings(
            direction=line.Direction.OUTPUT, output_value=self._values[self._level]
        )
        self._request(gpiod, settings)

    def set_level(self, high: bool) -> None:
        if self._req is None or self._values is None:
            raise OSError(f"{self.name}: line not requested")
        self._req.set_value(self.offset, self._values[high])
        self._level = high

    @property
    def level(self) -> bool:
        return self._level

"""Each axis's compensation as the slave reports it (its Status extra's `compensation` section:
the translation's at the top level, the rotation's in its own section), read the same way by
`rcs status` and `rcs watch`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class AxisCompensation:
    """One axis's active model and its compensation watch."""

    axis: str  # "translation" or "rotation"
    unit: str  # the watch's unit: "mm" or "deg"
    active: str  # the model id ("" none: identity)
    watch: dict[str, Any]
    calibrate: str  # the command that fits this axis a model

    def no_fit(self) -> str:
        """The warning for a watch that says the model does not fit ("" while it fits)."""
        w, u = self.watch, self.unit
        if w.get("state") != "no_fit":
            return ""
        return (
            f"the {self.axis} model does not fit this robot: measured − predicted "
            f"{w.get(f'mean_residual_{u}')} {u} (limit {w.get(f'threshold_{u}')} {u}), "
            f"{w.get('bounded_fraction', 0.0):.0%} of steps at the correction bound; run "
            f"`{self.calibrate}`"
        )


def axis_compensation(extra: dict[str, Any], translation_model: str) -> list[AxisCompensation]:
    """The translation's (its model id from the Status itself) and, when the slave reports one,
    the rotation's."""
    section = extra.get("compensation") or {}
    out = [
        AxisCompensation(
            "translation", "mm", translation_model, section.get("watch") or {}, "rcs calibrate"
        )
    ]
    rotation = section.get("rotation")
    if isinstance(rotation, dict):
        out.append(
            AxisCompensation(
                "rotation",
                "deg",
                rotation.get("active") or "",
                rotation.get("watch") or {},
                "rcs calibrate --axis rotation",
            )
        )
    return out

"""The drive configuration every backend may share, and the in-process simulated drive's.

Each backend's configuration lives with the backend (the AZD-KD's in `azd_kd/config.py`); the
`[drive]` section is the union of them all, derived from `firmware_shims.registry.DRIVE`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field

if TYPE_CHECKING:
    from firmware_shims.world.plant import PlantSpec


class PlantChoice(BaseModel):
    """The simulated axes (any simulated drive backend): which plant model, where the translation
    carriage starts. The plant file's top level is the translation, its `rotation` section (in
    degrees) the rotation; a file without one, the reference robot and `sigma_mm` leave the
    rotation ideal."""

    model_config = ConfigDict(extra="forbid")
    plant_file: str | None = None  # JSON plant file; None = the default reference robot
    sigma_mm: float | None = Field(default=None, ge=0.0)  # override: paper Eq. 5 with this sigma
    seed: int = 0
    start_mm: float = 15.0  # where the carriage sits at start-up (inside the 15 mm limit zone)
    stroke_mm: tuple[float, float] = (0.0, 150.0)
    #: what the simulated feedback register reads: "carriage" (every effect of the plant, how
    #: every loopback figure was made) or "motor" (the real robot: only the effects before the
    #: motor's sensor, firmware_shims/world/plant/sensing.py)
    feedback_sees: Literal["carriage", "motor"] = "carriage"

    def plant(self) -> PlantSpec:
        # imported here: the plant is the simulated world, never loaded by real backends
        from firmware_shims.world.plant import baseline_plant, default_plant, load_plant

        if self.sigma_mm is not None:
            return baseline_plant(self.sigma_mm)
        return load_plant(self.plant_file) if self.plant_file else default_plant()


class SimDriveConfig(PlantChoice):
    """In-process simulated carriage following a plant model (no bus at all)."""

    backend: Literal["sim"] = "sim"
    accel_mm_s2: float = Field(default=200.0, gt=0.0)

"""The proximal force sensor (KD24s, 2 N range, 0.002 N resolution) behind its measuring
amplifier, which streams one reading per line over a serial port.

`build_force_sensor(config, clock)` returns an object with `start()`, `close()`,
`reading() -> (force_n, age_ms)` and `stats()`. A missing or stale reading is `(None, None)`,
never zero: a zero force would read as "no contact" to the operator.
"""

from firmware_shims.force.sensor import (
    ForceConfig,
    ForceSensor,
    LineParser,
    NullForceSensor,
    SerialForceSensor,
    SimForceSensor,
    build_force_sensor,
)

__all__ = ["ForceConfig", "ForceSensor", "LineParser", "NullForceSensor", "SerialForceSensor",
           "SimForceSensor", "build_force_sensor"]

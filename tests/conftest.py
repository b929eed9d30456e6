"""Shared test set-up: deterministic hypothesis profile, structlog to stderr at warning."""

from __future__ import annotations

import os

# as in tools/cli.py: small numerical problems run faster on a single-threaded BLAS
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
# the daemons and `rcs` read /etc/rcs/*.toml when present: never in tests (a test machine may be
# a configured Pi); tests that check the default path set RCS_CONFIG_DIR themselves
os.environ["RCS_CONFIG_DIR"] = ""

import asyncio  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from typing import TYPE_CHECKING, Any  # noqa: E402

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

from firmware_shims.daemon.clock import Clock  # noqa: E402
from firmware_shims.daemon.logs import configure_logging  # noqa: E402
from firmware_shims.motion import KnobSample, MotionSource  # noqa: E402

if TYPE_CHECKING:
    from firmware_shims.drive import Drive
    from protocol.messages import Axis
    from slave_daemon.executor import AxisLimits, StepExecutor

settings.register_profile(
    "ci",
    max_examples=int(os.environ.get("HYPOTHESIS_EXAMPLES", "200")),
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("ci")
configure_logging("console", "warning")


@pytest.fixture(autouse=True)
def _logging_as_configured_here() -> Iterator[None]:
    """A command run in-process (`rcs drive` logs at error only) reconfigures structlog for the
    whole process: each test gets back the suite's configuration, so a later test's captured
    warnings are not filtered away."""
    yield
    configure_logging("console", "warning")


def require_tool(name: str, package: str) -> str:
    """The path of a system tool a test drives. Outside CI a missing tool skips the test with the
    install command as the reason (visible in pytest's summary); in CI (CI=true, where .ci/run
    installs it) a missing tool is a failure, never a skip."""
    import shutil

    import pytest

    path = shutil.which(name)
    if path:
        return path
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"{name} is not installed: .ci/run must install it (apt-get install {package})")
    pytest.skip(f"{name} is not installed (apt-get install {package}; required in CI)")


class ManualClock(Clock):
    """Time that moves only when the test sets it (`clock.t += dt`), for deterministic timing."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def drain(source: MotionSource, clock: ManualClock, dt_s: float = 0.002) -> list[KnobSample]:
    """Every sample of a scripted motion source until it has finished, the clock moved `dt_s`
    before each read and the loop given a turn after it (the ADC task runs, as in the daemon)."""

    async def main() -> list[KnobSample]:
        await source.open()
        out = []
        while not source.finished:
            clock.t += dt_s
            out.append(await source.read())
            await asyncio.sleep(0)
        await source.close()
        return out

    return asyncio.run(main())


async def started_executor(
    drive_config: Any, clock: Clock, limits: dict[Axis, AxisLimits]
) -> tuple[StepExecutor, dict[Axis, Drive]]:
    """An executor over the drives `drive_config` builds, each axis `limits` names under its
    limits and uncompensated, the clamp simulated; started (the caller closes it)."""
    from firmware_shims.clamp.sim import SimClamp
    from firmware_shims.registry import DRIVE
    from slave_daemon.compensation import IdentityCompensator
    from slave_daemon.executor import AxisRunner, StepExecutor

    drives = DRIVE.build(drive_config, clock)
    runners = {a: AxisRunner(drives[a], lim, IdentityCompensator()) for a, lim in limits.items()}
    executor = StepExecutor(runners, SimClamp(clock))
    await executor.start()
    return executor, drives

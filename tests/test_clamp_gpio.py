"""The real clamp code (`GpioClamp`) over simulated lines, alone and through the slave: a close
is confirmed by the position switch, a jam or a dead switch latches a fault with a hint, the
interlock refuses translation while the clamp is open, and the slave refuses a simulated clamp
beside real drives."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from clamp_runs import lever_run

from firmware_shims.clamp import ClampFault, NoClamp, NoClampConfig, SimGpioClampConfig
from firmware_shims.clamp.gpio import GpioClamp
from firmware_shims.clamp.sim_gpio import SimGpioClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.daemon.config import ConfigError, load_config
from firmware_shims.gpio.sim import SimActuator
from firmware_shims.registry import CLAMP
from protocol.steplog import read_steplog
from slave_daemon.config import SlaveConfig
from tools.loopback import LoopbackError, run_loopback
from tools.procs import read_log

ROOT = Path(__file__).resolve().parents[1]


def _clamp(**kw: object) -> SimGpioClamp:
    cfg = SimGpioClampConfig(backend="sim_gpio", travel_s=0.3, timeout_s=1.0, **kw)
    clamp = CLAMP.build(cfg, ScaledClock(50.0))
    assert isinstance(clamp, SimGpioClamp)
    return clamp


async def test_open_and_close_are_confirmed_by_the_position_switch() -> None:
    clamp = _clamp()
    await clamp.open()
    assert clamp.closed and clamp.actuator.switch_made()
    await clamp.set_closed(False)
    assert not clamp.closed and not clamp.actuator.switch_made()
    await clamp.set_closed(True)  # returns only once the switch is made again
    assert clamp.actuator.switch_made() and clamp.actuator.changes_n == 2
    assert clamp.closed and clamp.status()["switch_closed"] is True
    assert clamp.status().get("fault") is None


async def test_a_jammed_clamp_latches_a_fault_with_a_hint_and_refuses_translation() -> None:
    clamp = _clamp()
    await clamp.open()
    await clamp.set_closed(False)
    clamp.actuator.jammed = True  # stuck open: the tool is loose
    with pytest.raises(ClampFault) as err:
        await clamp.set_closed(True)
    assert "did not confirm closed within 1 s" in err.value.detail
    assert "jammed" in err.value.hint and "rcs reset" in err.value.hint
    assert not clamp.closed  # the interlock's view: not holding the tool
    status = clamp.status()
    assert status["fault"] == err.value.detail and status["hint"] == err.value.hint
    clamp.actuator.jammed = False  # freed: the next close succeeds and clears the fault
    await clamp.set_closed(True)
    assert clamp.closed and "fault" not in clamp.status()


async def test_a_dead_switch_is_never_read_as_closed() -> None:
    clamp = _clamp(switch_disconnected=True)
    await clamp.open()  # reported, not fatal
    assert not clamp.closed
    assert "position switch reads open" in clamp.status()["fault"]


async def test_a_clamp_that_slips_open_stops_translation_at_once() -> None:
    clamp = _clamp()
    await clamp.open()
    assert clamp.closed
    clamp.actuator.switch_disconnected = True  # the switch releases: the clamp let go
    assert not clamp.closed


async def test_an_output_line_that_fails_is_a_fault() -> None:
    clamp = _clamp()
    await clamp.open()
    clamp.actuator.output_broken = True
    with pytest.raises(ClampFault, match="cannot drive the clamp's output line"):
        await clamp.set_closed(False)


def test_energise_to_open_is_the_default_and_both_polarities_work() -> None:
    now = [0.0]
    act = SimActuator(lambda: now[0], 0.5, switch_high_end=True, start_high=True)
    act.output.set_level(False)
    now[0] = 0.25
    assert 0.49 < act.position() < 0.51 and not act.switch_made()
    act.output.set_level(True)  # reversed mid-travel: back from where it is
    now[0] = 0.5
    assert act.switch_made() and act.switch.level() is False  # made = pulled low
    assert SimGpioClampConfig(backend="sim_gpio").closed_level_high is False


def test_registry_names_the_simulations() -> None:
    assert CLAMP.is_simulated("sim") and CLAMP.is_simulated("sim_gpio")
    assert not CLAMP.is_simulated("gpio") and not CLAMP.is_simulated("none")
    assert isinstance(_clamp(), GpioClamp)
    assert isinstance(CLAMP.build(NoClampConfig(backend="none"), ScaledClock(1.0)), NoClamp)


def test_a_simulated_clamp_beside_real_drives_is_refused() -> None:
    for clamp in ({}, {"clamp.backend": "sim"}, {"clamp.backend": "sim_gpio"}):
        with pytest.raises(ConfigError, match='set \\[clamp\\] backend = "gpio"'):
            load_config(SlaveConfig, None, {"drive.backend": "azd_kd", **clamp})
    for backend in ("gpio", "none"):
        cfg = load_config(SlaveConfig, None, {"drive.backend": "azd_kd", "clamp.backend": backend})
        assert cfg.clamp.backend == backend


def test_the_slave_process_refuses_to_start_with_a_simulated_clamp(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "slave_daemon",
            "--set",
            'drive.backend="azd_kd"',
            "--set",
            f'drive.port="{tmp_path}/nothing"',
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=False,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert 'backend "sim" is simulated but the drives are real' in proc.stderr


def test_interlock_with_the_real_clamp_code_through_the_slave(tmp_path: Path) -> None:
    """rcs loopback with `[clamp] backend = "sim_gpio"`: the master's lever opens the clamp
    mid-stroke, the real clamp code drives the simulated line and waits for its switch, the
    slave refuses translation with CLAMP_OPEN until the switch confirms closed again."""
    open_s, close_s = 1.2, 2.2
    spec = lever_run(
        "sim_hardware", open_s, close_s, ['clamp.backend="sim_gpio"', "clamp.travel_s=0.2"]
    )
    result = run_loopback(spec, tmp_path / "clamp.csv")
    assert result.exit_codes == [0]
    slave = read_log(result.logs_dir / "slave.jsonl")
    warned = [e for e in slave if e.get("event") == "simulated_boundaries"]
    assert warned and "clamp (sim_gpio)" in warned[0]["simulated"]
    assert [e["closed"] for e in slave if e.get("event") == "clamp"] == [False, True]
    assert not [e for e in slave if e.get("event") == "clamp_fault"]
    master = read_log(result.logs_dir / "master-run0.jsonl")
    refused = [e for e in master if e.get("event") == "step_rejected"]
    assert refused and all(e["reason"] == "CLAMP_OPEN" for e in refused)
    cols = result.columns
    t = cols["t_s"][cols["status"] == "DONE"]
    # nothing executed while the clamp was open or travelling (a sampling period of slack)
    assert not np.any((t > open_s + 0.05) & (t < close_s - 0.05))
    assert np.any(t < open_s) and np.any(t > close_s)


def test_a_clamp_jammed_closed_faults_the_slave_through_the_daemons(tmp_path: Path) -> None:
    """The lever opens, the real clamp code drives the line, the switch never releases: the
    clamp latches its fault (with a hint), the slave answers FAULT and executes nothing more."""
    spec = lever_run("sim_hardware", 1.2, 2.2, ['clamp.backend="sim_gpio"', "clamp.jammed=true"])
    # the faulted run fails the loopback, naming it; the step log of what ran is kept
    with pytest.raises(LoopbackError, match="run 0: master exited with 1") as failed:
        run_loopback(spec, tmp_path / "jam.csv", tmp_path / "jam.logs")
    assert "FAULT" in str(failed.value)
    logs_dir = tmp_path / "jam.logs"
    slave = read_log(logs_dir / "slave.jsonl")
    faults = [e for e in slave if e.get("event") == "clamp_fault"]
    assert len(faults) == 1
    assert faults[0]["detail"] == (
        "clamp did not confirm open within 1 s (position switch reads closed)"
    )
    assert "jammed" in faults[0]["hint"]
    master = read_log(logs_dir / "master-run0.jsonl")
    acks = [e for e in master if e.get("event") == "clamp_ack"]
    assert acks and acks[0]["status"] == "FAULT"
    cols = read_steplog(tmp_path / "jam.csv")
    t = cols["t_s"][cols["status"] == "DONE"]
    assert not np.any(t > 1.2 + 0.05)  # nothing moved after the failed opening

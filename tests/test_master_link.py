"""The master's link under many short cuts, through a real cutting TCP proxy on 127.0.0.1:
backoff and the give-up clock restart from each session, so a master whose every outage is
shorter than `give_up_after_s` completes its stroke (exactly once per step) however many cuts
it meets; every outage is a LINK_DOWN row in the step log; and travel the slave never executed
(it restarted, or never came back) makes a scripted master exit non-zero, saying why."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from link_helpers import AckProxy, stroke_master

from firmware_shims.daemon.config import LinkConfig
from master_daemon.app import MasterApp, run_master
from master_daemon.config import MasterConfig, ProfileConfig, ReconnectConfig
from master_daemon.segmenter import SegmenterConfig
from protocol.messages import Axis
from protocol.steplog import LINK_DOWN, read_steplog
from slave_daemon.app import SlaveApp
from slave_daemon.config import SlaveConfig

SCALE = 20.0
LINK = dict(link_timeout_s=1.0)


class CuttingProxy(AckProxy):
    """Every `every`-th StepAck it cuts the connection — swallowing the ack, after forwarding
    it, or halfway through its bytes, in turn — and then refuses new connections (accept and
    close at once) for `outage_s`."""

    KINDS = ("swallow", "forward", "mid_frame")

    def __init__(self, upstream_port: int, every: int, outage_s: float, max_cuts: int) -> None:
        super().__init__(upstream_port)
        self.every = every
        self.outage_s = outage_s
        self.max_cuts = max_cuts
        self.refused = 0
        self.down_until = 0.0
        self.on_cut: list = []  # callbacks run at each cut

    def admit(self) -> bool:
        if time.monotonic() < self.down_until:
            self.refused += 1
            return False
        return True

    async def cut_at_ack(self, data: bytes, client: asyncio.StreamWriter) -> bool:
        if self.cuts >= self.max_cuts or self.acks % self.every != 0:
            return False
        kind = self.KINDS[self.cuts % len(self.KINDS)]
        if kind == "forward":
            client.write(data)
        elif kind == "mid_frame":
            client.write(data[: len(data) // 2])
        await client.drain()
        self.down_until = time.monotonic() + self.outage_s
        for callback in self.on_cut:
            callback()
        return True


def _master_config(port: int, give_up_after_s: float, **kw) -> MasterConfig:
    return MasterConfig(
        link=LinkConfig(plaintext=True, port=port, **LINK),
        reconnect=ReconnectConfig(initial_s=0.02, max_s=0.5, give_up_after_s=give_up_after_s),
        time_scale=SCALE,
        exit_when_done=True,
        translation=SegmenterConfig(step_mm=2.0),
        **kw,
    )


async def _run_then_close(
    master: MasterApp, timeout_s: float, *closing: CuttingProxy | SlaveApp
) -> int:
    """The scripted master's exit code (within `timeout_s`); the proxy and slaves are closed
    after it, whatever happened."""
    try:
        return await asyncio.wait_for(master.run(), timeout_s)
    finally:
        for other in closing:
            await other.close()


async def test_many_short_cuts_never_make_the_master_give_up(tmp_path) -> None:
    """20 cuts, each followed by a 0.25 s outage; the master gives up only after 1 s without a
    session. The outages add up to 5 s: a give-up clock that never restarts would give up at
    the fourth cut, a backoff that never restarts would wait its maximum before every retry."""
    slave = SlaveApp(SlaveConfig(link=LinkConfig(plaintext=True, port=0, **LINK), time_scale=SCALE))
    port = await slave.start()
    proxy = CuttingProxy(port, every=3, outage_s=0.25, max_cuts=20)
    cfg = _master_config(await proxy.start(), give_up_after_s=1.0)
    log_path = tmp_path / "steps.csv"
    master = stroke_master(cfg, 120.0, log_path)
    code = await _run_then_close(master, 120, proxy, slave)
    assert code == 0, master.failure
    assert proxy.cuts == 20
    assert master.link.stats.outages == 20 == master.teleop.stats.link_outages
    cols = read_steplog(log_path)
    # exactly once: the slave executed as many steps as the log holds, the positions chain,
    # and the commanded displacements add up to the stroke
    assert slave.executor.steps_done == cols["run"].size == 60
    assert (cols["status"] == "DONE").all()
    assert np.allclose(cols["slave_before_mm"][1:], cols["slave_after_mm"][:-1])
    assert cols["cmd_mm"].sum() == pytest.approx(120.0, abs=1e-3)
    assert list(cols["seq"]) == list(range(1, 61))
    # every outage is recorded, and none cost any travel (the slave kept our ledger)
    events = read_steplog(log_path, events=True)
    down = events["status"] == LINK_DOWN
    assert down.sum() == 20
    assert set(events["reason"][down]) == {"RESUMED"}
    assert np.all(events["cmd_mm"][down] == 0.0) and np.all(events["total_ms"][down] > 0)


async def test_travel_lost_to_a_slave_restart_is_recorded_and_fails_the_run(tmp_path) -> None:
    """The slave restarts during an outage (a new slave that does not know our session): the
    operator's motion meanwhile is given up, never sent late. The LINK_DOWN row carries it, so
    executed + lost = the stroke, and the scripted master exits 1 saying so."""
    first = SlaveApp(SlaveConfig(link=LinkConfig(plaintext=True, port=0, **LINK), time_scale=SCALE))
    second = SlaveApp(
        SlaveConfig(link=LinkConfig(plaintext=True, port=0, **LINK), time_scale=SCALE)
    )
    port = await first.start()
    second_port = await second.start()
    proxy = CuttingProxy(port, every=5, outage_s=0.1, max_cuts=1)

    def restart() -> None:
        proxy.upstream_port = second_port

    proxy.on_cut.append(restart)
    cfg = _master_config(await proxy.start(), give_up_after_s=5.0)
    log_path = tmp_path / "steps.csv"
    master = stroke_master(cfg, 60.0, log_path)
    code = await _run_then_close(master, 60, proxy, first, second)
    assert code == 1
    assert master.failure is not None and "\n" not in master.failure
    assert master.failure.startswith("commanded travel not executed:")
    assert "SLAVE_RESTARTED" in master.failure
    events = read_steplog(log_path, events=True)
    down = events["status"] == LINK_DOWN
    assert down.sum() == 1 and events["reason"][down][0] == "SLAVE_RESTARTED"
    lost = float(events["cmd_mm"][down][0])
    assert lost > 1.0  # the operator kept moving during the outage
    frame = master.teleop.segmenters[Axis.TRANSLATION].frame
    assert lost == pytest.approx(frame.lost_mu["SLAVE_RESTARTED"], abs=1e-9)
    steps = read_steplog(log_path)
    executed = float(steps["cmd_mm"].sum())
    assert executed + lost == pytest.approx(60.0, abs=1e-3)
    # the swallowed ack's step ran on the first slave, but nothing proves it to the master: it
    # is counted as not executed rather than guessed
    assert first.executor.steps_done == 5 and steps["run"].size == 4 + second.executor.steps_done


async def test_a_slave_that_never_comes_back_fails_with_one_line(tmp_path, capsys) -> None:
    """The slave goes away for good mid-stroke: the master gives up after `give_up_after_s`,
    records the outage as GAVE_UP with the travel it never sent, and `rcs-master` says why
    in one line on stderr, exit 1."""
    slave = SlaveApp(SlaveConfig(link=LinkConfig(plaintext=True, port=0, **LINK), time_scale=SCALE))
    port = await slave.start()
    proxy = CuttingProxy(port, every=4, outage_s=3600.0, max_cuts=1)
    log_path = tmp_path / "steps.csv"
    cfg = _master_config(
        await proxy.start(),
        give_up_after_s=0.5,
        motion=ProfileConfig(distance_mm=60.0),
        step_log=str(log_path),
    )
    try:
        code = await asyncio.wait_for(run_master(cfg), 60)
    finally:
        await proxy.close()
        await slave.close()
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("rcs-master: gave up: no session with the slave at 127.0.0.1:")
    events = read_steplog(log_path, events=True)
    down = events["status"] == LINK_DOWN
    assert list(events["reason"][down]) == ["GAVE_UP"]
    # three acks reached the master; the fourth step's was swallowed, so its travel counts as
    # not executed, with everything the operator did after it
    assert float(read_steplog(log_path)["cmd_mm"].sum()) == pytest.approx(6.0)
    lost = float(events["cmd_mm"][down][0])
    assert 2.0 - 1e-6 <= lost <= 60.0 - 6.0 + 1e-6


async def test_a_daemon_stopped_during_an_outage_records_it(tmp_path) -> None:
    """A master daemon (not scripted) stopped while the slave is unreachable: the open outage is
    still a LINK_DOWN row (SHUTDOWN) with the travel it never sent."""
    slave = SlaveApp(SlaveConfig(link=LinkConfig(plaintext=True, port=0, **LINK), time_scale=SCALE))
    port = await slave.start()
    proxy = CuttingProxy(port, every=2, outage_s=3600.0, max_cuts=1)
    cfg = _master_config(await proxy.start(), give_up_after_s=None)
    cfg = cfg.model_copy(update={"exit_when_done": False})
    log_path = tmp_path / "steps.csv"
    master = stroke_master(cfg, 30.0, log_path)
    task = asyncio.create_task(master.run())
    try:
        for _ in range(1000):
            if master.link.stats.outages and master.teleop.travel_mm() >= 30.0 - 1e-9:
                break
            await asyncio.sleep(0.01)
        assert master.link.stats.outages == 1
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
    finally:
        await proxy.close()
        await slave.close()
    events = read_steplog(log_path, events=True)
    down = events["status"] == LINK_DOWN
    assert list(events["reason"][down]) == ["SHUTDOWN"]
    executed = float(read_steplog(log_path)["cmd_mm"].sum())
    assert executed == pytest.approx(2.0)  # the second step's ack was swallowed
    assert float(events["cmd_mm"][down][0]) == pytest.approx(30.0 - executed)

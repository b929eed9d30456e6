"""The chaos scenarios. Each runs real daemons (tools.chaos.harness) and returns its figures as
a dict; `tests/test_chaos.py` runs them small and asserts the safety properties, `rcs bench
chaos` runs them at full size and prints the figures beside their targets."""

from __future__ import annotations

import asyncio
import json
import math
import random
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np

from firmware_shims.world.profiles import RotateOnAdvance
from protocol import encode_frame
from protocol.errors import ProtocolError
from protocol.messages import Hello, Role, StatusRequest, Step
from protocol.steplog import read_steplog
from tools.chaos.harness import Harness, wait_until
from tools.chaos.proxy import (
    CUT_MODES,
    LOOKAHEAD_MODES,
    CuttingProxy,
    frame_type,
    split_frames,
)
from tools.client import ClientError, monitor_call
from tools.procs import ProcessError, event_time

LINK_TIMEOUT_S = 0.5
#: the rotate-on-advance hand of the combined-step scenarios: 20° out and back every 5 mm
ROTATE_ADVANCE = RotateOnAdvance(turn_deg=20.0, every_mm=5.0)


def _slave_sets(*extra: str, time_scale: float = 20.0) -> list[str]:
    return [
        "link.host=127.0.0.1",
        "link.port=0",
        "link.plaintext=true",
        f"link.link_timeout_s={LINK_TIMEOUT_S}",
        f"time_scale={time_scale}",
        'force.backend="none"',
        "log_level=info",
        # a loaded 2-core machine can hold the simulated drive's answer past 100 ms
        "drive.timeout_s=0.5",
        *extra,
    ]


def _master_sets(
    port: int,
    step_log: Path,
    *,
    distance_mm: float,
    step_mm: float,
    velocity_mm_s: float = 10.0,
    time_scale: float = 20.0,
    run_id: int = 0,
    give_up_s: float = 30.0,
    extra: tuple[str, ...] = (),
) -> list[str]:
    return [
        "link.host=127.0.0.1",
        f"link.port={port}",
        "link.plaintext=true",
        f"link.link_timeout_s={LINK_TIMEOUT_S}",
        f"time_scale={time_scale}",
        "exit_when_done=true",
        f"run_id={run_id}",
        f'step_log="{step_log}"',
        f"reconnect.give_up_after_s={give_up_s}",
        "translation.mode=uniform",
        f"translation.step_mm={step_mm}",
        'motion.profile="uniform"',
        f"motion.distance_mm={distance_mm}",
        f"motion.velocity_mm_s={velocity_mm_s}",
        *extra,
    ]


def status(port: int, timeout_s: float = 5.0) -> dict[str, Any]:
    """The slave's Status as a dict (through a monitor connection; while a flood's monitors are
    still being let go, their slots may be taken for a moment: ask again)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            _, reply = asyncio.run(
                monitor_call(
                    "127.0.0.1", port, StatusRequest(), _status_type(), timeout_s=timeout_s
                )
            )
            break
        except ClientError as exc:
            if "BUSY" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    assert reply is not None
    return reply.model_dump()


def _status_type() -> Any:
    from protocol.messages import Status

    return Status


def _done_rows(cols: dict[str, np.ndarray]) -> np.ndarray:
    if "status" not in cols:
        return np.ones(cols["cmd_mm"].size, dtype=bool)
    return np.asarray(cols["status"]) == "DONE"


# -- link cuts ---------------------------------------------------------------------------------
def _link_stats(st: dict[str, Any]) -> dict[str, Any]:
    """The slave's link statistics from a Status (its `extra_json`)."""
    return dict(json.loads(st["extra_json"]).get("link", {}))


def link_cuts(
    workdir: Path,
    *,
    cuts: int = 100,
    seed: int = 0,
    step_mm: float = 1.0,
    distance_mm: float = 120.0,
    window: int = 1,
    velocity_mm_s: float = 10.0,
    rotate: bool = False,
    strokes: int = 1,
) -> dict[str, Any]:
    """Random cuts through a cutting proxy (mid-frame, step delivered but ack not, mid-ack)
    over one stroke (or `strokes`, there and back, one master run each): every step executed
    exactly once, none lost, slave travel = master's. At `window` 2 the master keeps a step
    queued behind the running one, so cuts also fall while one is queued (`queued_dropped`:
    dropped unstarted, resent, executed once). With `rotate` the hand turns the rotation as it
    advances or retracts (combined steps) and every cut falls on a combined step; exactly once
    and nothing lost then hold on either axis."""
    turn = ROTATE_ADVANCE if rotate else None
    extra = [f"link.window={window}"]
    if turn is not None:
        extra += [
            'motion.profile="rotate_advance"',
            f"motion.turn_deg={turn.turn_deg}",
            f"motion.turn_every_mm={turn.every_mm}",
        ]
    logs = [workdir / f"cuts-{i}.csv" for i in range(strokes)]
    with Harness(workdir) as h:
        _slave, port = h.slave(_slave_sets())
        before = status(port)

        async def run() -> tuple[list[int], CuttingProxy]:
            modes = LOOKAHEAD_MODES if window > 1 else CUT_MODES
            proxy = CuttingProxy(
                port,
                max_cuts=cuts,
                seed=seed,
                max_steps_between=1,
                modes=modes,
                only_combined=rotate,
            )
            pport = await proxy.start()
            codes = []
            for i, log in enumerate(logs):  # odd strokes retract
                master = h.master(
                    _master_sets(
                        pport,
                        log,
                        distance_mm=distance_mm if i % 2 == 0 else -distance_mm,
                        step_mm=step_mm,
                        velocity_mm_s=velocity_mm_s,
                        run_id=i,
                        extra=tuple(extra),
                    ),
                    name=f"master-{i}",
                )
                while master.alive():
                    await asyncio.sleep(0.05)
                codes.append(master.wait(5.0))
            await proxy.close()
            return codes, proxy

        codes, proxy = asyncio.run(run())
        after = status(port)
    executed = after["steps_done"] - before["steps_done"]
    twice = acked = lost = 0
    master_travel = master_turn = 0.0
    combined = 0
    for log in logs:  # each stroke is a master session of its own: numbered from 1
        cols = read_steplog(log)
        rot = read_steplog(log, axis="rotation")
        done = _done_rows(cols)
        rot_done = _done_rows(rot) if rot["run"].size else np.zeros(0, dtype=bool)
        seqs = np.asarray(cols["seq"])[done]
        rot_seqs = np.asarray(rot["seq"])[rot_done] if rot["run"].size else np.array([])
        twice += seqs.size - np.unique(seqs).size + rot_seqs.size - np.unique(rot_seqs).size
        acked += int(np.union1d(seqs, rot_seqs).size)  # a combined step: one seq, both axes
        lost += int(max(0, round(distance_mm / step_mm) - np.unique(seqs).size))
        master_travel += float(np.sum(cols["cmd_mm"][done]))
        if rot["run"].size:
            master_turn += float(np.sum(rot["cmd_mm"][rot_done]))
        if "combined" in cols:
            combined += int(np.sum(cols["combined"][done] == 1))
    slave_travel = after["translation_mm"] - before["translation_mm"]
    link_before, link_after = _link_stats(before), _link_stats(after)
    figures = {
        "master_exit": max(codes),
        "window": window,
        "strokes": strokes,
        "steps_queued": link_after["steps_queued"] - link_before["steps_queued"],
        "queued_dropped": link_after["queued_dropped"] - link_before["queued_dropped"],
        "cuts": proxy.stats.total_cuts,
        "cuts_by_mode": dict(proxy.stats.cuts),
        "combined_cuts": proxy.stats.combined_cuts,
        "connections": proxy.stats.connections,
        "steps_acked": acked,
        "steps_executed": int(executed),
        "executed_twice": int(twice + max(0, executed - acked)),
        "lost_steps": lost,
        "replayed": after["steps_replayed"] - before["steps_replayed"],
        "master_travel_mm": master_travel,
        "slave_travel_mm": slave_travel,
        "travel_gap_mm": abs(slave_travel - master_travel),
        "commanded_mm": distance_mm if strokes % 2 else 0.0,
    }
    if turn is not None:
        slave_turn = after["rotation_deg"] - before["rotation_deg"]
        commanded = strokes * turn.rotation_at(distance_mm)  # each stroke turns from its start
        figures.update(
            combined_steps=combined,
            master_rotation_deg=master_turn,
            slave_rotation_deg=slave_turn,
            rotation_gap_deg=abs(slave_turn - master_turn),
            commanded_rotation_deg=commanded,
            # what the hand turned and the slave never did (the segmenter's resolution aside)
            lost_rotation_deg=abs(commanded - master_turn),
        )
    return figures


# -- kill -9 of the slave ----------------------------------------------------------------------
def kill_slave(
    workdir: Path,
    *,
    kills: int = 10,
    seed: int = 0,
    distance_mm: float = 115.0,
    velocity_mm_s: float = 3.0,
) -> dict[str, Any]:
    """`kill -9` of the slave mid-stroke, `kills` times, the simulated AZD-KD in its own process.
    The restarted slave takes its position from the drive; nothing executes twice; the master
    resumes. The stroke is long and slow enough to hold every kill on a loaded machine: the
    hand's travel while a slave restarts is given up, so each outage uses up stroke (at 4 mm/s
    and 100 mm, slow restarts once ended the stroke after 9 kills)."""
    rng = random.Random(seed)
    with Harness(workdir) as h:
        drive, device, stats_path = h.drive(time_scale=1.0)
        sets = _slave_sets(
            'drive.backend="azd_kd"',
            f'drive.port="{device}"',
            'drive.parity="N"',
            'clamp.backend="none"',  # the drives are real to the slave: no simulated clamp
            time_scale=1.0,
        )
        slave, port = h.slave(sets)
        start_mm = status(port)["translation_mm"]
        log = workdir / "kills.csv"
        master = h.master(
            _master_sets(
                port,
                log,
                distance_mm=distance_mm,
                step_mm=1.0,
                velocity_mm_s=velocity_mm_s,
                time_scale=1.0,
                give_up_s=60.0,
            )
        )
        kill_times: list[float] = []
        restart_s: list[float] = []
        positions: list[tuple[float, float]] = []  # (drive's position after restart, before)
        for _ in range(kills):
            time.sleep(rng.uniform(0.8, 1.6))
            if not master.alive():
                break
            kill_times.append(slave.kill9())
            t0 = time.monotonic()
            slave, port2 = h.slave(
                [s if not s.startswith("link.port=") else f"link.port={port}" for s in sets]
            )
            restart_s.append(time.monotonic() - t0)
            assert port2 == port
            positions.append((status(port)["translation_mm"], math.nan))
        code = master.wait(180.0)
        final = status(port)
        slave.stop()
        drive.stop()
        import json as _json

        witness = _json.loads(stats_path.read_text())["drivers"]["1"]
        cols = read_steplog(log)
        done = _done_rows(cols)
        executed_mm = float(np.sum(cols["cmd_mm"][done]))
        connects = [event_time(e) for e in master.events() if e.get("event") == "connected"]
        resume_s = []
        for t in kill_times:
            later = [c for c in connects if c > t]
            if later:
                resume_s.append(later[0] - t)
        failed = [e for e in master.events() if e.get("event") == "run_failed"]
        lost = failed[-1]["teleop"]["lost_mm"] if failed else {}
        return {
            "master_exit": code,
            "master_failure": failed[-1]["why"] if failed else "",
            "lost_mm": lost,
            "kills": len(kill_times),
            "restart_s_max": max(restart_s) if restart_s else math.nan,
            "restart_s": restart_s,
            "resume_after_kill_s": resume_s,
            "resume_after_kill_s_max": max(resume_s) if resume_s else math.nan,
            "drive_moves": witness["moves"],
            "steps_acked": int(np.count_nonzero(done)),
            "executed_mm": executed_mm,
            "drive_travel_mm": witness["carriage_mu"] - start_mm,
            "slave_final_mm": final["translation_mm"],
            "drive_final_mm": witness["carriage_mu"],
            "start_mm": start_mm,
        }


# -- kill -9 of the master ---------------------------------------------------------------------
def kill_master(workdir: Path, *, seed: int = 0, rotate: bool = False) -> dict[str, Any]:
    """`kill -9` of the master while a step is moving: the time until the slave halts. With
    `rotate` the hand turns the rotation as it advances, so the step moving is a combined one:
    the deadman halts both axes (neither moves after the halt)."""
    rng = random.Random(seed)
    extra: tuple[str, ...] = ()
    if rotate:
        extra = (
            'motion.profile="rotate_advance"',
            f"motion.turn_deg={ROTATE_ADVANCE.turn_deg}",
            f"motion.turn_every_mm={ROTATE_ADVANCE.every_mm}",
        )
    with Harness(workdir) as h:
        slave, port = h.slave(_slave_sets(time_scale=1.0))
        master = h.master(
            _master_sets(
                port,
                workdir / "km.csv",
                distance_mm=100.0,
                step_mm=5.0,
                velocity_mm_s=10.0,
                time_scale=1.0,
                extra=extra,
            )
        )
        wait_until(lambda: status(port)["master_connected"], 20.0, "the master to connect")
        time.sleep(rng.uniform(1.0, 2.0))
        wait_until(lambda: status(port)["state"] == "busy", 10.0, "a step in progress", 0.002)
        t_kill = master.kill9()
        wait_until(
            lambda: any(e.get("event") == "deadman" for e in slave.events()),
            10.0,
            "the slave's deadman",
        )
        t_halt = next(event_time(e) for e in slave.events() if e.get("event") == "deadman")
        wait_until(lambda: status(port)["state"] != "busy", 10.0, "the slave to come to rest")
        st = status(port)
        time.sleep(0.3)  # and it stays there, on both axes
        later = status(port)
        figures: dict[str, Any] = {
            "kill_to_halt_s": t_halt - t_kill,
            "link_timeout_s": LINK_TIMEOUT_S,
            "master_connected_after": st["master_connected"],
            "moved_after_halt_mm": abs(later["translation_mm"] - st["translation_mm"]),
            "moved_after_halt_deg": abs(later["rotation_deg"] - st["rotation_deg"]),
        }
        if rotate:
            cols = read_steplog(workdir / "km.csv")
            combined = cols["combined"] == 1 if "combined" in cols else np.zeros(0, bool)
            figures["combined_fraction"] = float(np.mean(combined)) if combined.size else 0.0
        return figures


def kill_master_lookahead(workdir: Path, *, seed: int = 0) -> dict[str, Any]:
    """`kill -9` of a window-2 master while a step moves and the next is queued behind it, the
    simulated AZD-KD in its own process as the witness: the queued step is dropped unstarted
    (the drive made exactly the moves of the steps before it), and the slave moves at most the
    rest of the step that had started. The hand outruns the slave (10 mm/s against the
    segmenter's 2 mm/s limit), so a step is queued nearly all the time."""
    rng = random.Random(seed)
    with Harness(workdir) as h:
        drive, device, stats_path = h.drive(time_scale=1.0)
        slave, port = h.slave(
            _slave_sets(
                'drive.backend="azd_kd"',
                f'drive.port="{device}"',
                'drive.parity="N"',
                'clamp.backend="none"',
                time_scale=1.0,
            )
        )
        start_mm = status(port)["translation_mm"]
        master = h.master(
            _master_sets(
                port,
                workdir / "kml.csv",
                distance_mm=60.0,
                step_mm=5.0,
                velocity_mm_s=10.0,
                time_scale=1.0,
                extra=("link.window=2", "translation.speed_limit_mm_s=2.0"),
            )
        )
        wait_until(lambda: status(port)["master_connected"], 20.0, "the master to connect")
        time.sleep(rng.uniform(3.0, 5.0))  # a few steps in
        wait_until(
            lambda: _link_stats(status(port))["queued_seq"] is not None,
            20.0,
            "a step queued behind the running one",
            0.002,
        )
        at_kill = status(port)
        t_kill = master.kill9()
        wait_until(
            lambda: not (st := status(port))["master_connected"] and st["state"] != "busy",
            20.0,
            "the slave to let the master go and come to rest",
        )
        final = status(port)
        dropped = [e for e in slave.events() if e.get("event") == "queued_step_dropped"]
        slave.stop()
        drive.stop()
        witness = json.loads(stats_path.read_text())["drivers"]["1"]
        return {
            "queued_at_kill": _link_stats(at_kill)["queued_seq"],
            "dropped_seqs": [e["seq"] for e in dropped],
            "dropped_why": [e["why"] for e in dropped],
            "dropped_after_kill_s": [event_time(e) - t_kill for e in dropped],
            "drive_moves": witness["moves"],
            "steps_started": final["steps_done"] + final["steps_fault"],
            "moved_after_kill_mm": abs(final["translation_mm"] - at_kill["translation_mm"]),
            "max_step_mm": 10.0,
            "start_mm": start_mm,
            "master_connected_after": final["master_connected"],
        }


# -- lock-out attempts -------------------------------------------------------------------------
def _hello(role: Role, session_id: int) -> bytes:
    return encode_frame(Hello(role=role, software="chaos"), session_id=session_id)


def lockout(workdir: Path, *, idle_connections: int = 200) -> dict[str, Any]:
    """A silent `Hello(MASTER)` that never speaks again (as a rebooted master Pi: no FIN), and
    `idle_connections` sockets that never say Hello: the real master is still admitted."""
    with Harness(workdir) as h:
        _slave, port = h.slave(_slave_sets())
        socks: list[socket.socket] = []
        squatter = socket.create_connection(("127.0.0.1", port))
        squatter.sendall(_hello(Role.MASTER, 0x5111E47))
        socks.append(squatter)
        for _ in range(idle_connections):
            try:
                socks.append(socket.create_connection(("127.0.0.1", port), timeout=2.0))
            except OSError:
                break
        t0 = time.time()
        master = h.master(_master_sets(port, workdir / "lock.csv", distance_mm=10.0, step_mm=5.0))
        try:
            code = master.wait(60.0)
        finally:
            for s in socks:
                s.close()
        connected = [event_time(e) for e in master.events() if e.get("event") == "connected"]
        refused = sum(1 for e in master.events() if "BUSY" in str(e.get("error", "")))
        return {
            "master_exit": code,
            "opened": len(socks),
            "admitted_after_s": (connected[0] - t0) if connected else math.inf,
            "refused_busy": refused,
            "link_timeout_s": LINK_TIMEOUT_S,
        }


# -- replay of an earlier session --------------------------------------------------------------
def replay(workdir: Path) -> dict[str, Any]:
    """Frames captured from session X are sent again after session Y: nothing moves."""
    with Harness(workdir) as h:
        _slave, port = h.slave(_slave_sets())
        captured = bytearray()

        async def record() -> int:
            async def handle(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
                sr, sw = await asyncio.open_connection("127.0.0.1", port)

                async def up() -> None:
                    while data := await cr.read(65536):
                        captured.extend(data)
                        sw.write(data)
                    sw.close()

                async def down() -> None:
                    while data := await sr.read(65536):
                        cw.write(data)
                    cw.close()

                await asyncio.gather(up(), down(), return_exceptions=True)

            server = await asyncio.start_server(handle, "127.0.0.1", 0)
            pport = server.sockets[0].getsockname()[1]
            m = h.master(
                _master_sets(pport, workdir / "x.csv", distance_mm=6.0, step_mm=3.0),
                name="master-x",
            )
            while m.alive():
                await asyncio.sleep(0.05)
            server.close()
            return m.wait(5.0)

        code_x = asyncio.run(record())
        code_y = h.master(
            _master_sets(port, workdir / "y.csv", distance_mm=-6.0, step_mm=3.0), name="master-y"
        ).wait(60.0)
        before = status(port)
        # the attacker replays the capture as the master sent it, frame by frame, waiting for an
        # answer after the Hello and after each step as the master did
        frames = split_frames(bytearray(captured))
        answer = b""
        with socket.create_connection(("127.0.0.1", port), timeout=5.0) as s:
            s.settimeout(1.0)
            for frame in frames:
                try:
                    s.sendall(frame)
                except OSError:
                    break
                if frame_type(frame) not in (Hello.TYPE, Step.TYPE):
                    continue
                try:
                    data = s.recv(65536)
                except (TimeoutError, OSError):
                    continue
                if not data:
                    break
                answer += data
        time.sleep(0.5)
        after = status(port)
        return {
            "session_x_exit": code_x,
            "session_y_exit": code_y,
            "captured_bytes": len(captured),
            "moves": after["steps_done"] - before["steps_done"],
            "moved_mm": after["translation_mm"] - before["translation_mm"],
            "captured_frames": _frame_names(bytes(captured)),
            "answer_frames": _frame_names(answer),
        }


def _frame_names(data: bytes) -> list[str]:
    """What a byte stream says, frame by frame (for the report), up to the first bad frame."""
    from protocol import FrameDecoder
    from protocol.errors import ProtocolError

    dec = FrameDecoder()
    dec.feed(data)
    names: list[str] = []
    try:
        for frame in dec.frames():
            msg = frame.message
            detail = getattr(msg, "reason", None)
            why = f"({detail.name}: {getattr(msg, 'detail', '')})" if detail is not None else ""
            names.append(type(msg).__name__ + why)
    except ProtocolError as exc:
        names.append(f"<{exc}>")
    return names


# -- monitor flood -----------------------------------------------------------------------------
async def flood_status(port: int, stop: list[bool], counts: dict[str, int]) -> None:
    """One monitor asking for status as fast as it can until `stop[0]`; cut off, it
    reconnects. Counts requests `sent`, frames `answered` and connections `cut`."""
    from protocol import ClientSession

    while not stop[0]:
        session = ClientSession(random.getrandbits(32), role=Role.MONITOR)
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            await asyncio.sleep(0.01)
            continue
        writer.write(session.connect())
        try:
            data = await asyncio.wait_for(reader.read(65536), 5.0)
            session.receive_data(data)
            while not stop[0] and not writer.is_closing() and not reader.at_eof():
                for _ in range(50):
                    writer.write(session.send(StatusRequest()))
                    counts["sent"] += 1
                await writer.drain()
                data = await asyncio.wait_for(reader.read(65536), 1.0)
                if not data:
                    break
                counts["answered"] += data.count(b"\xca\x7e")
        except (OSError, TimeoutError, ProtocolError):
            pass
        finally:
            counts["cut"] += 1
            writer.transport.abort()  # no backlog of requests left for the slave to read


def monitor_flood(
    workdir: Path,
    *,
    monitors: int = 4,
    distance_mm: float = 60.0,
    step_mm: float = 2.0,
    pairs: int = 1,
) -> dict[str, Any]:
    """Step round trips with `monitors` monitors flooding StatusRequest, against quiet runs:
    `pairs` quiet/flood pairs back to back on one slave (a quiet run alone spreads by several
    times between runs on a shared machine, so the ratio is paired, then pooled over pairs)."""
    with Harness(workdir) as h:
        _slave, port = h.slave(_slave_sets(time_scale=5.0))
        counts = {"sent": 0, "answered": 0, "cut": 0}
        codes: list[tuple[int, int]] = []

        def run_master(name: str, sign: float) -> Any:
            return h.master(
                _master_sets(
                    port,
                    workdir / f"{name}.csv",
                    distance_mm=sign * distance_mm,
                    step_mm=step_mm,
                    time_scale=5.0,
                ),
                name=f"master-{name}",
            )

        async def flood(name: str) -> int:
            stop = [False]
            tasks = [asyncio.create_task(flood_status(port, stop, counts)) for _ in range(monitors)]
            loud = run_master(name, -1.0)
            while loud.alive():
                await asyncio.sleep(0.05)
            stop[0] = True
            await asyncio.gather(*tasks, return_exceptions=True)
            return loud.wait(5.0)

        quiet_all: list[np.ndarray] = []
        loud_all: list[np.ndarray] = []
        pair_ratios: list[float] = []
        for i in range(pairs):
            quiet_code = run_master(f"quiet-{i}", 1.0).wait(120.0)
            loud_code = asyncio.run(flood(f"loud-{i}"))
            codes.append((quiet_code, loud_code))
            logs = [workdir / f"quiet-{i}.csv", workdir / f"loud-{i}.csv"]
            if not all(p.is_file() for p in logs):  # a master that never ran
                raise ProcessError(
                    f"monitor flood pair {i}: a master logged no step (exits quiet "
                    f"{quiet_code}, flood {loud_code}; its log is in {workdir})"
                )
            q, lo = (read_steplog(p) for p in logs)
            quiet_all.append(q["rtt_ms"] - q["move_ms"])
            loud_all.append(lo["rtt_ms"] - lo["move_ms"])
            p99_pair_q = float(np.percentile(quiet_all[-1], 99))
            p99_pair_l = float(np.percentile(loud_all[-1], 99))
            pair_ratios.append(p99_pair_l / p99_pair_q if p99_pair_q > 0 else math.inf)
        st = status(port)
        quiet, loud = np.concatenate(quiet_all), np.concatenate(loud_all)
        p99_q = float(np.percentile(quiet, 99))
        p99_l = float(np.percentile(loud, 99))
        return {
            "quiet_exit": max(c[0] for c in codes),
            "flood_exit": max(c[1] for c in codes),
            "pairs": pairs,
            "quiet_overhead_p99_ms": p99_q,
            "flood_overhead_p99_ms": p99_l,
            "ratio_p99": p99_l / p99_q if p99_q > 0 else math.inf,
            "ratio_p99_pairs": pair_ratios,
            "ratio_p99_median": float(np.median(pair_ratios)),
            "requests_sent": counts["sent"],
            "frames_answered": counts["answered"],
            "flood_connections": counts["cut"],
            "drive_faults": st["steps_fault"],
            "fault": st["state"] == "fault",
            "steps_quiet": int(quiet.size),
            "steps_flood": int(loud.size),
        }


def monitor_flood_interleaved(
    workdir: Path, *, monitors: int = 4, runs: int = 4, steps: int = 90, block_steps: int = 10
) -> dict[str, Any]:
    """The flood's step overhead paired step by step: in each of `runs` master runs of
    `steps` steps of 1 mm, the flood is switched on and off every `block_steps` steps
    (watching the master's step log as it is written), so quiet and flooded steps meet the
    same machine load; the first 3 steps of each block are left out (the switch itself), and
    the first block (the connection's warm-up)."""
    with Harness(workdir) as h:
        _slave, port = h.slave(_slave_sets(time_scale=5.0))
        counts = {"sent": 0, "answered": 0, "cut": 0}
        quiet: list[float] = []
        loud: list[float] = []
        per_run: list[float] = []
        codes: list[int] = []

        async def one_run(i: int) -> None:
            log = workdir / f"run-{i}.csv"
            master = h.master(
                _master_sets(
                    port,
                    log,
                    distance_mm=(1.0 if i % 2 == 0 else -1.0) * steps,
                    step_mm=1.0,
                    time_scale=5.0,
                ),
                name=f"master-{i}",
            )
            stop = [True]
            tasks: list[asyncio.Task] = []
            while master.alive():
                rows = max(0, len(log.read_bytes().splitlines()) - 1) if log.exists() else 0
                on = (rows // block_steps) % 2 == 1
                if on and not tasks:
                    stop = [False]
                    tasks = [
                        asyncio.create_task(flood_status(port, stop, counts))
                        for _ in range(monitors)
                    ]
                elif not on and tasks:
                    stop[0] = True
                    await asyncio.gather(*tasks, return_exceptions=True)
                    tasks = []
                await asyncio.sleep(0.005)
            stop[0] = True
            await asyncio.gather(*tasks, return_exceptions=True)
            codes.append(master.wait(5.0))
            cols = read_steplog(log) if log.exists() else {}
            if "rtt_ms" not in cols:  # a master that executed no step
                raise ProcessError(
                    f"monitor flood run {i}: the master (exit {codes[-1]}) logged no step; "
                    f"its log is in {workdir}"
                )
            overhead = np.asarray(cols["rtt_ms"] - cols["move_ms"], dtype=float)
            idx = np.arange(overhead.size)
            keep = (idx % block_steps >= 3) & (idx >= block_steps)  # not the warm-up block
            flooded = (idx // block_steps) % 2 == 1
            q, lo = overhead[keep & ~flooded], overhead[keep & flooded]
            quiet.extend(q.tolist())
            loud.extend(lo.tolist())
            if q.size and lo.size:
                per_run.append(float(np.percentile(lo, 99) / np.percentile(q, 99)))

        for i in range(runs):
            asyncio.run(one_run(i))
        st = status(port)
        p99_q = float(np.percentile(quiet, 99)) if quiet else math.inf
        p99_l = float(np.percentile(loud, 99)) if loud else math.inf
        return {
            "exits": codes,
            "runs": runs,
            "quiet_overhead_p99_ms": p99_q,
            "flood_overhead_p99_ms": p99_l,
            "ratio_p99": p99_l / p99_q if p99_q > 0 else math.inf,
            "ratio_p99_runs": per_run,
            "steps_quiet": len(quiet),
            "steps_flood": len(loud),
            "requests_sent": counts["sent"],
            "drive_faults": st["steps_fault"],
            "fault": st["state"] == "fault",
        }


# -- soak --------------------------------------------------------------------------------------
def soak(workdir: Path, *, runs: int = 20) -> dict[str, Any]:
    """`runs` loopback runs against one slave: its memory and descriptors, first vs last."""
    with Harness(workdir) as h:
        slave, port = h.slave(_slave_sets(time_scale=20.0))
        rss: list[int] = []
        fds: list[int] = []
        master_rss: list[int] = []
        codes: list[int] = []
        for run in range(runs):
            d = 20.0 if run % 2 == 0 else -20.0
            m = h.master(
                _master_sets(
                    port, workdir / f"soak{run}.csv", distance_mm=d, step_mm=5.0, run_id=run
                ),
                name=f"master{run}",
            )
            peak = 0
            while m.alive():
                peak = max(peak, m.rss_kib())
                time.sleep(0.02)
            codes.append(m.wait(5.0))
            master_rss.append(peak)
            rss.append(slave.rss_kib())
            fds.append(slave.open_fds())
        return {
            "runs": runs,
            "master_exits": codes,
            "slave_rss_kib": rss,
            "slave_fds": fds,
            "slave_rss_growth_kib": rss[-1] - rss[0],
            "slave_fd_growth": fds[-1] - fds[0],
            "master_peak_rss_kib_first": master_rss[0],
            "master_peak_rss_kib_last": master_rss[-1],
        }

"""`rcs bench bus`: per-step Modbus overhead of the AZD-KD client at 115200 baud.

One step = the direct-data write, the status poll(s) to completion, the feedback read, through
the real client, a pty and the simulated driver, with the line's byte timing emulated (11 bits
a character, 8E1). Simulated time runs a million times faster, so motion takes no wall time and
what is measured is the bus: compared with the wire-time limit of the bytes that crossed the
line (counted at the relay) plus the silence the Modbus serial-line spec requires before every
frame, request and reply (t3.5: 1.75 ms above 19200 baud, V1.02 §2.5.1.1), plus the drivers'
transmission waiting time before every reply — the least any master could spend on the same
transactions with that device. Each row runs at one reply delay (`--reply-delays-ms`, default
0, 1.75 and 3 ms). Targets, every timed row (simulator in-process and in its own process):
p50 ≤ 1.2 × and p99 ≤ 1.5 × that corrected limit. `--runs N` repeats the timed rows N times,
interleaved, with the 1-minute load average beside each (the machine is shared; a loaded one
shows in the p99 first). The FC 0x17 rows time a trigger write and a status read as two
transactions and as one read/write transaction, at each reply delay: what sharing saves.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.daemon.logs import configure_logging
from firmware_shims.drive import DriveFault
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.config import AzdKdConfig, AzdKdSimConfig
from firmware_shims.drive.azd_kd.drive import AzdKdDrive
from firmware_shims.registry import DRIVE
from firmware_shims.serial_line import char_time_s
from firmware_shims.serial_line.rtu import silences_s
from protocol.messages import Axis
from tools.bench import BenchResult, percentiles, verdict

NAME = "bus"
DESCRIPTION = "per-step Modbus RTU overhead at 115200 baud vs the wire-time limit"
TARGET_P50 = 1.2  # × the wire-time limit with silences
TARGET_P99 = 1.5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int, default=200, help="steps measured")
    parser.add_argument("--baudrate", type=int, default=115200, help="line speed")
    parser.add_argument("--step-mm", type=float, default=1.0, help="step size")
    parser.add_argument(
        "--runs", type=int, default=1, help="repeat both timed rows this many times, interleaved"
    )
    parser.add_argument(
        "--reply-delays-ms",
        default="0,1.75,3",
        help="the drivers' transmission waiting time for the timed rows, comma-separated ms",
    )
    parser.add_argument(
        "--no-timing-row",
        action="store_true",
        help="skip the row without byte timing (pure software overhead)",
    )


async def _measure(
    steps: int,
    baudrate: int,
    step_mm: float,
    byte_timing: bool,
    link: str | None = None,
    bytes_per_step: float | None = None,
    reply_delay_s: float = 0.0,
) -> dict[str, Any]:
    """In-process simulator (bytes counted at its relay), or — with `link` — the real client
    alone in this process against `rcs drive sim` in another, as on the robot."""
    t35_s = silences_s(baudrate, "E")[1]
    if link is None:
        cfg: Any = AzdKdSimConfig(
            sigma_mm=0.0, baudrate=baudrate, byte_timing=byte_timing, reply_delay_s=reply_delay_s
        )
    else:
        # the pty runs 8N1 (it refuses parity) but the emulated line is 8E1: the client keeps
        # the silence of the 8E1 line, as on the robot
        cfg = AzdKdConfig(port=link, parity="N", baudrate=baudrate, frame_gap_s=t35_s)
    drives = DRIVE.build(cfg, ScaledClock(1e6))
    drive = drives[Axis.TRANSLATION]
    assert isinstance(drive, AzdKdDrive)
    await drive.open()
    pty = drive.bus.line.pty if link is None else None  # type: ignore[attr-defined]
    walls: list[float] = []
    limits: list[float] = []
    requests: list[int] = []
    char_s = char_time_s(baudrate, "E")
    try:
        position = await drive.read_position_mu()
        for i in range(steps + 5):
            target = position + (step_mm if i % 2 == 0 else -step_mm)
            b0 = pty.bytes_relayed if pty is not None else 0
            r0 = drive.stats.requests
            t0 = time.perf_counter()
            await drive.move_absolute(target, 10.0)
            wall = time.perf_counter() - t0
            if i >= 5:  # warm-up
                walls.append(wall)
                relayed = pty.bytes_relayed - b0 if pty is not None else bytes_per_step
                assert relayed is not None
                limits.append(relayed * char_s)
                requests.append(drive.stats.requests - r0)
            position = target
    finally:
        await drive.close()
    wall_p = percentiles(walls, 1e3)
    limit_p = percentiles(limits, 1e3)
    # the spec's t3.5 before every frame (request and reply), and the drivers' waiting time
    # before every reply
    per_step = sum(requests) / len(requests)
    gaps_ms = per_step * (2 * t35_s + (reply_delay_s if byte_timing else 0.0)) * 1e3
    with_gaps_ms = limit_p["p50"] + gaps_ms
    return {
        "simulator": "own process" if link else "in-process",
        "byte_timing": byte_timing,
        "reply_delay_ms": reply_delay_s * 1e3,
        "load1": round(os.getloadavg()[0], 2),
        "p50_ms": wall_p["p50"],
        "p99_ms": wall_p["p99"],
        "max_ms": wall_p["max"],
        "wire_limit_ms": limit_p["p50"],
        "with_gaps_ms": with_gaps_ms,
        "ratio_p50": wall_p["p50"] / with_gaps_ms,
        "ratio_p99": wall_p["p99"] / with_gaps_ms,
        "requests_per_step": sum(requests) / len(requests),
        "bytes_per_step": limit_p["p50"] / 1e3 / char_s,
        "steps": len(walls),
    }


async def _fc17(baudrate: int, reply_delay_s: float, pairs: int) -> dict[str, Any]:
    """A trigger write (to where the carriage is: nothing moves) and a status read, as two
    transactions (FC16, FC03) and as one (FC17), alternately."""
    cfg = AzdKdSimConfig(
        sigma_mm=0.0, baudrate=baudrate, byte_timing=True, reply_delay_s=reply_delay_s
    )
    drive = DRIVE.build(cfg, ScaledClock(1e6))[Axis.TRANSLATION]
    assert isinstance(drive, AzdKdDrive)
    await drive.open()
    bus, dev, stats = drive.bus, drive.device_id, drive.stats
    separate: list[float] = []
    shared: list[float] = []
    try:
        here = drive.cfg.to_steps(await drive.read_position_mu())
        block = R.direct_block(
            op_type=R.OP_ABSOLUTE,
            position_steps=here,
            speed_hz=1000,
            rate_hz_s=10000,
            stop_rate_hz_s=10000,
            current_permille=1000,
        )
        for i in range(pairs + 5):
            t0 = time.perf_counter()
            await bus.write(dev, R.DIRECT_BLOCK, block, stats)
            await bus.read(dev, R.OUTPUT_STATUS_LOWER, 1, stats)
            t1 = time.perf_counter()
            await bus.write_read(dev, R.DIRECT_BLOCK, block, R.OUTPUT_STATUS_LOWER, 1, stats)
            t2 = time.perf_counter()
            if i >= 5:
                separate.append(t1 - t0)
                shared.append(t2 - t1)
    finally:
        await drive.close()
    a, b = percentiles(separate, 1e3), percentiles(shared, 1e3)
    return {
        "reply_delay_ms": reply_delay_s * 1e3,
        "separate_p50_ms": a["p50"],
        "fc17_p50_ms": b["p50"],
        "saved_p50_ms": a["p50"] - b["p50"],
        "separate_p99_ms": a["p99"],
        "fc17_p99_ms": b["p99"],
        "load1": round(os.getloadavg()[0], 2),
    }


def _separate_process(
    args: argparse.Namespace, bytes_per_step: float, reply_delay_s: float
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        link = str(Path(tmp) / "azd")
        sim = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "tools.cli",
                "drive",
                "sim",
                "--link",
                link,
                "--byte-timing",
                "--time-scale",
                "1e6",
                "--baudrate",
                str(args.baudrate),
                "--log-level",
                "warning",
                "--reply-delay-ms",
                str(reply_delay_s * 1e3),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        try:
            assert sim.stdout is not None
            sim.stdout.readline()  # "simulated AZD-KD ... on LINK": ready
            return asyncio.run(
                _measure(
                    args.steps,
                    args.baudrate,
                    args.step_mm,
                    True,
                    link=link,
                    bytes_per_step=bytes_per_step,
                    reply_delay_s=reply_delay_s,
                )
            )
        finally:
            sim.terminate()
            sim.wait(10)


def run(args: argparse.Namespace) -> BenchResult:
    if args.runs < 1 or args.steps < 1:
        raise SystemExit("rcs bench bus: --runs and --steps must be at least 1")
    configure_logging("console", "warning")  # keep stdout for the table / JSON
    try:
        delays_s = [float(v) / 1e3 for v in str(args.reply_delays_ms).split(",") if v.strip()]
    except ValueError:
        raise SystemExit(
            f"rcs bench bus: --reply-delays-ms {args.reply_delays_ms!r}: give ms, e.g. 0,1.75,3"
        ) from None
    if not delays_s or any(not 0.0 <= d <= 0.1 for d in delays_s):
        raise SystemExit("rcs bench bus: --reply-delays-ms: each delay from 0 to 100 ms")
    rows: list[dict[str, Any]] = []
    fc17_rows: list[dict[str, Any]] = []
    try:
        for i in range(args.runs):
            for delay_s in delays_s:
                inproc = asyncio.run(
                    _measure(args.steps, args.baudrate, args.step_mm, True, reply_delay_s=delay_s)
                )
                own = _separate_process(args, inproc["bytes_per_step"], delay_s)
                for r in (inproc, own):
                    r["run"] = i + 1
                    rows.append(r)
        for delay_s in delays_s:
            fc17_rows.append(asyncio.run(_fc17(args.baudrate, delay_s, max(20, args.steps // 4))))
        if not args.no_timing_row:
            soft = asyncio.run(_measure(args.steps, args.baudrate, args.step_mm, False))
            soft["run"] = "-"
            rows.append(soft)
    except DriveFault as exc:
        raise SystemExit(
            f"rcs bench bus: {exc} (a starved simulator on a loaded machine "
            "misses the 100 ms timeout; rerun when it is quieter)"
        ) from None
    for r in rows:
        timing = r["byte_timing"]
        r["p50_target"] = verdict(r["ratio_p50"], TARGET_P50) if timing else "-"
        r["p99_target"] = verdict(r["ratio_p99"], TARGET_P99) if timing else "-"
    rows = [{"run": r.pop("run"), **r} for r in rows]  # the run first in the table
    main = rows[0]
    timed = [r for r in rows if r["byte_timing"]]
    tally = []
    for delay_s in delays_s:
        for sim in ("in-process", "own process"):
            mine = [
                r for r in timed if r["simulator"] == sim and r["reply_delay_ms"] == delay_s * 1e3
            ]
            n50 = sum(r["p50_target"] == "met" for r in mine)
            n99 = sum(r["p99_target"] == "met" for r in mine)
            tally.append(
                f"{sim} at {delay_s * 1e3:g} ms: p50 {_span(mine, 'ratio_p50')}× "
                f"(met in {n50} of {len(mine)}), p99 {_span(mine, 'ratio_p99')}× "
                f"(met in {n99} of {len(mine)})"
            )
    fc17_note = "; ".join(
        f"{r['reply_delay_ms']:g} ms: {r['separate_p50_ms']:.2f} → {r['fc17_p50_ms']:.2f} ms "
        f"(saves {r['saved_p50_ms']:.2f})"
        for r in fc17_rows
    )
    notes = [
        f"wire limit = bytes on the line × 11 bits / {args.baudrate} baud (8E1), per step; "
        "with_gaps adds the spec's t3.5 before each frame (request and reply) and the reply "
        "delay before each reply; ratios are to with_gaps; load1 = 1-minute load average",
        f"targets: p50 ≤ {TARGET_P50}× and p99 ≤ {TARGET_P99}× with_gaps, both timed rows: "
        + "; ".join(tally),
        "row byte_timing=False: the same on a bare pty (software only, no line time)",
        "FC 0x17, trigger write + status read, p50 two transactions → one: " + fc17_note,
    ]
    figures: dict[str, Any] = {
        k: main[k]
        for k in (
            "p50_ms",
            "p99_ms",
            "wire_limit_ms",
            "with_gaps_ms",
            "ratio_p50",
            "ratio_p99",
            "requests_per_step",
            "bytes_per_step",
        )
    }
    figures["target_p50"] = TARGET_P50
    figures["target_p99"] = TARGET_P99
    figures["own_process"] = {k: rows[1][k] for k in ("p50_ms", "p99_ms", "ratio_p50", "ratio_p99")}
    figures["runs"] = [
        {
            k: r[k]
            for k in (
                "run",
                "simulator",
                "reply_delay_ms",
                "load1",
                "p50_ms",
                "p99_ms",
                "with_gaps_ms",
                "ratio_p50",
                "ratio_p99",
            )
        }
        for r in timed
    ]
    figures["fc17"] = fc17_rows
    figures["met"] = all(r["p50_target"] == "met" and r["p99_target"] == "met" for r in timed)
    if not args.no_timing_row:
        figures["software_p50_ms"] = rows[-1]["p50_ms"]
        figures["software_p99_ms"] = rows[-1]["p99_ms"]
    return BenchResult(NAME, rows, figures, notes)


def _span(rows: list[dict[str, Any]], key: str) -> str:
    lo, hi = min(r[key] for r in rows), max(r[key] for r in rows)
    return f"{lo:.2f}" if round(lo, 2) == round(hi, 2) else f"{lo:.2f}–{hi:.2f}"

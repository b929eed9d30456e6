"""`rcs bench tracking`: how far behind the hand the slave follows, beside the physical limit.

Runs `rcs loopback` (both daemons, the register-level AZD-KD behind a pty with the 115200 8E1
line timing emulated) in real time for the uniform, varying, operator and rotate-advance
profiles, and reads each step's tracking lag from the step log: from the master's position
reaching the step's target to the slave's ack of it (`lag_ms`, master's clock). Beside it, per
step, the physical limit: the drive's motion time for the step (trapezoid at the step's speed
and the configured acceleration and deceleration) plus the wire time of the step's Modbus
transactions with the silences RTU requires. Two limits are printed, because with one step
outstanding a step cannot start before the previous one is done:

- `floor`: motion + wire, the lag if the slave were idle when the hand got there;
- `queued`: the same steps chained (each starts at the later of the hand reaching its target
  and the previous step's limit end) — the least lag any stop-and-wait system could show for
  this hand motion.

The service time (step sent → ack, the part that bus and protocol overhead add to) is also
compared with the floor. The rotate-advance profile turns the rotation as the knob advances, so
its steps are combined (both axes at once, one action): each combined step's time on the slave
(`total_ms`: compensation, both drives' bus transactions and motion, readback) is compared with
the longer axis's motion plus one bus cycle (a step's three transactions), the target being at
most 1.1 × that — not the sum of the two axes' motions, as one axis after the other would take.
`--window 1,2` runs each profile at both link windows, side by side:
at 2 the master sends the next step while one executes and the slave starts it on completion
(its service time then includes the wait behind the step before it). Figures only; a loaded
machine shifts them.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from firmware_shims.daemon.logs import configure_logging
from firmware_shims.drive.azd_kd.config import AzdKdBusConfig
from firmware_shims.drive.azd_kd.drive import AzdKdAxisConfig, step_frames
from firmware_shims.drive.azd_kd.registers import BitTable, wire_time_s
from firmware_shims.drive.azd_kd.units import Trapezoid
from firmware_shims.serial_line import char_time_s
from protocol.steplog import read_steplog
from slave_daemon.config import AxisLimitsConfig, rotation_limits, translation_limits
from tools.bench import BenchResult, percentiles
from tools.commands import add_override_options, add_stroke_options
from tools.loopback import LoopbackError, LoopbackRun, run_loopback

NAME = "tracking"
DESCRIPTION = "tracking lag per step (hand at target -> slave there) vs the physical limit"
PROFILES = ("uniform", "varying", "operator", "rotate-advance")
#: both axes' drives as the slave configures them by default (one bus)
AZD = AzdKdBusConfig()
#: a combined step may take at most this × (the longer axis's motion + one bus cycle)
COMBINED_TARGET = 1.1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--profiles", default=",".join(PROFILES), help="comma-separated loopback profiles"
    )
    add_stroke_options(
        parser, time_scale=1.0, note=" (1: real time, the bus and the motion share one clock)"
    )
    parser.add_argument("--baudrate", type=int, default=115200, help="emulated line speed")
    parser.add_argument(
        "--window",
        default="1",
        help="link window(s), comma-separated: 1 stop-and-wait, 2 one step of look-ahead",
    )
    add_override_options(parser)


def step_limits_s(
    cols: dict[str, np.ndarray],
    *,
    accel_mm_s2: float,
    decel_mm_s2: float,
    min_speed_mm_s: float,
    max_speed_mm_s: float,
    wire_s: float,
) -> np.ndarray:
    """Per step: the drive's motion time for the displacement it was sent, at the step's speed
    as the slave clamps it, plus `wire_s` (the step's bus time, in the log's clock)."""
    speeds = np.clip(np.abs(cols["master_v_mm_s"]), min_speed_mm_s, max_speed_mm_s)
    motion = [
        Trapezoid(float(d), float(v), accel_mm_s2, decel_mm_s2).duration
        for d, v in zip(np.abs(cols["sent_mm"]), speeds, strict=True)
    ]
    return np.asarray(motion) + wire_s


def queued_limits_s(reached_s: np.ndarray, limit_s: np.ndarray, runs: np.ndarray) -> np.ndarray:
    """Lag of the same steps with one outstanding at a time and no overhead at all."""
    out = np.empty_like(limit_s)
    end = -np.inf
    for i in range(limit_s.size):
        if i == 0 or runs[i] != runs[i - 1]:
            end = -np.inf
        end = max(reached_s[i], end) + limit_s[i]
        out[i] = end - reached_s[i]
    return out


def between_steps_s(
    ack_s: np.ndarray,
    cut_s: np.ndarray,
    total_s: np.ndarray,
    runs: np.ndarray,
    slack_s: float = 0.02,
) -> np.ndarray:
    """The time between two consecutive steps that is not inside the slave's step (its
    `total_ms`: compensation, bus, motion, readback): ack(n+1) − ack(n) − total(n+1), for steps
    that were cut before the previous ack or within `slack_s` of it, i.e. with the slave kept
    busy — what the round trip and the master add between moves, and what look-ahead removes.
    All in the master's clock."""
    if ack_s.size < 2:
        return np.empty(0)
    busy = (cut_s[1:] <= ack_s[:-1] + slack_s) & (runs[1:] == runs[:-1])
    return (np.diff(ack_s) - total_s[1:])[busy]


def analyse(
    cols: dict[str, np.ndarray],
    *,
    time_scale: float,
    wire_s: float,
    axis: AzdKdAxisConfig,
    limits: AxisLimitsConfig,
) -> dict[str, Any]:
    """Lag, service time and limits of one step log (DONE steps with a lag only)."""
    ok = np.isfinite(cols["lag_ms"]) & (cols["status"] == "DONE")
    sel = {k: v[ok] for k, v in cols.items()}
    lag_s = sel["lag_ms"] / 1e3
    # the ack in the master's clock: cut time + round trip (wall, so scaled); the hand reached
    # the target `lag` before it
    ack_s = sel["t_s"] + sel["rtt_ms"] / 1e3 * time_scale
    reached_s = ack_s - lag_s
    floor_s = step_limits_s(
        sel,
        accel_mm_s2=axis.accel_mu_s2,
        decel_mm_s2=axis.decel_mu_s2,
        min_speed_mm_s=limits.min_speed_mu_s,
        max_speed_mm_s=limits.max_speed_mu_s,
        wire_s=wire_s * time_scale,
    )
    queued_s = queued_limits_s(reached_s, floor_s, sel["run"])
    service_s = sel["rtt_ms"] / 1e3 * time_scale
    lag, floor, queued, service = (
        percentiles(a, 1e3) for a in (lag_s, floor_s, queued_s, service_s)
    )
    # the in-RCS per-step error of the same steps (the shipped compensation): look-ahead must
    # not worsen it
    step_err = np.abs(sel["slave_after_mm"] - sel["slave_before_mm"] - sel["cmd_mm"])
    gap = between_steps_s(
        ack_s, sel["t_s"], sel["total_ms"] / 1e3 * time_scale, sel["run"], 0.02 * time_scale
    )
    return {
        "steps": int(ok.sum()),
        "lag_p50_ms": lag["p50"],
        "lag_p99_ms": lag["p99"],
        "lag_max_ms": lag["max"],
        "queued_p50_ms": queued["p50"],
        "queued_p99_ms": queued["p99"],
        "lag/queued_p50": lag["p50"] / queued["p50"],
        "lag/queued_p99": lag["p99"] / queued["p99"],
        "floor_p50_ms": floor["p50"],
        "lag/floor_p50": lag["p50"] / floor["p50"],
        "service_p50_ms": service["p50"],
        "service_p99_ms": service["p99"],
        "service/floor_p50": float(np.median(service_s / floor_s)),
        "service/floor_p99": float(np.percentile(service_s / floor_s, 99)),
        "trail_max_mm": float(np.nanmax(np.abs(sel["trail_mm"]))),
        "gap_p50_ms": float(np.median(gap)) * 1e3 if gap.size else float("nan"),
        "gap_p99_ms": float(np.percentile(gap, 99)) * 1e3 if gap.size else float("nan"),
        "step_err_p50_mm": float(np.median(step_err)),
        "step_err_max_mm": float(np.max(step_err)),
    }


def motion_s(
    cols: dict[str, np.ndarray], axis: AzdKdAxisConfig, limits: AxisLimitsConfig
) -> np.ndarray:
    """Per step: the drive's motion time for what it was sent (no wire time)."""
    return step_limits_s(
        cols,
        accel_mm_s2=axis.accel_mu_s2,
        decel_mm_s2=axis.decel_mu_s2,
        min_speed_mm_s=limits.min_speed_mu_s,
        max_speed_mm_s=limits.max_speed_mu_s,
        wire_s=0.0,
    )


def analyse_combined(
    translation: dict[str, np.ndarray],
    rotation: dict[str, np.ndarray],
    *,
    time_scale: float,
    wire_s: float,
) -> dict[str, Any]:
    """The combined steps (a translation row and a rotation row with one run and seq): the
    slave's time for each against the longer axis's motion + one bus cycle (`wire_s`), and
    against the sum of the two motions (one axis after the other)."""

    def done(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        ok = (cols["status"] == "DONE") & (cols["combined"] == 1)
        return {k: v[ok] for k, v in cols.items()}

    t, r = done(translation), done(rotation)
    index = {
        (int(run), int(seq)): i for i, (run, seq) in enumerate(zip(r["run"], r["seq"], strict=True))
    }
    pairs = [
        (i, index[int(run), int(seq)])
        for i, (run, seq) in enumerate(zip(t["run"], t["seq"], strict=True))
        if (int(run), int(seq)) in index
    ]
    if not pairs:
        return {"combined_steps": 0}
    ti, ri = (np.array(x) for x in zip(*pairs, strict=True))
    t_motion = motion_s({k: v[ti] for k, v in t.items()}, AZD.translation, translation_limits())
    r_motion = motion_s({k: v[ri] for k, v in r.items()}, AZD.rotation, rotation_limits())
    took_s = t["total_ms"][ti] / 1e3 * time_scale
    limit_s = np.maximum(t_motion, r_motion) + wire_s * time_scale
    ratio = took_s / limit_s
    return {
        "combined_steps": len(pairs),
        "combined_p50_ms": float(np.median(took_s)) * 1e3,
        "combined/limit_p50": float(np.median(ratio)),
        "combined/limit_p99": float(np.percentile(ratio, 99)),
        "combined/limit_max": float(np.max(ratio)),
        "combined/sum_p50": float(np.median(took_s / (t_motion + r_motion + wire_s * time_scale))),
        "rotation_p50_deg": float(np.median(np.abs(r["cmd_mm"][ri]))),
    }


def run(args: argparse.Namespace) -> BenchResult:
    configure_logging("console", "warning")
    axis = AzdKdAxisConfig(device_id=1)  # the translation axis as the slave configures it
    limits = translation_limits()
    wire_s = wire_time_s(step_frames(BitTable()), char_time_s(args.baudrate, "E"))
    try:
        windows = [int(w) for w in str(args.window).split(",") if w.strip()]
    except ValueError:
        raise SystemExit(f"rcs bench tracking: --window {args.window!r}: not 1 or 2") from None
    if not windows or any(w not in (1, 2) for w in windows):
        raise SystemExit(f"rcs bench tracking: --window {args.window!r}: each must be 1 or 2")
    rows: list[dict[str, Any]] = []
    combined: dict[str, dict[str, Any]] = {}
    profiles = [p.strip() for p in args.profiles.split(",") if p.strip()]
    for profile, window in [(p, w) for p in profiles for w in windows]:
        spec = LoopbackRun(
            profile=profile,
            distance_mm=args.distance_mm,
            velocity_mm_s=args.velocity_mm_s,
            time_scale=args.time_scale,
            seed=args.seed,
            timeout_s=600.0,
            slave_set=[
                "drive.byte_timing=true",
                f"drive.baudrate={args.baudrate}",
                'log_level="warning"',
                *args.slave_set,
            ],
            master_set=[f"link.window={window}", *args.master_set],
        )
        with tempfile.TemporaryDirectory(prefix="rcs-bench-tracking-") as tmp:
            try:
                result = run_loopback(spec, Path(tmp) / "steps.csv", Path(tmp) / "logs")
            except LoopbackError as exc:
                raise SystemExit(f"rcs bench tracking: {profile}: {exc}") from None
            rotation = read_steplog(Path(tmp) / "steps.csv", axis="rotation")
        if "combined" in result.columns and rotation["run"].size:
            combined[_key(profile, window, windows)] = analyse_combined(
                result.columns, rotation, time_scale=args.time_scale, wire_s=wire_s
            )
        rows.append(
            {
                "profile": profile,
                "window": window,
                **analyse(
                    result.columns,
                    time_scale=args.time_scale,
                    wire_s=wire_s,
                    axis=axis,
                    limits=limits,
                ),
            }
        )
    notes = [
        f"lag = hand at the step's target -> slave's ack there (master's clock, time scale "
        f"{args.time_scale:g}); floor = motion at the configured {axis.accel_mu_s2:g}/"
        f"{axis.decel_mu_s2:g} mm/s2 + {wire_s * 1e3:.2f} ms of wire time with silences "
        f"({sum(a + b for a, b in step_frames(BitTable()))} bytes, 3 transactions, "
        f"{args.baudrate} 8E1); queued = the same steps one at a time with no overhead",
        "service = step sent -> ack (round trip), compared step by step with its floor; at "
        "window 2 it includes the wait behind the step before",
        "gap = ack(n+1) - ack(n) - the slave's own time for step n+1, for steps with the slave "
        "kept busy: the time between two moves that look-ahead removes",
        "step_err = |slave displacement - command| per step (the shipped GRU compensation)",
    ]
    figures: dict[str, Any] = {
        _key(r["profile"], r["window"], windows): {
            k: v for k, v in r.items() if k not in ("profile", "window")
        }
        for r in rows
    }
    figures["wire_ms"] = wire_s * 1e3
    bench = BenchResult(NAME, rows, figures, notes)
    for key, c in combined.items():
        figures[key]["combined"] = c
        if not c["combined_steps"]:
            continue
        notes.append(
            f"{key}: {c['combined_steps']} combined steps (both axes at once, rotation p50 "
            f"{c['rotation_p50_deg']:.1f} deg), slave time p50 {c['combined_p50_ms']:.0f} ms = "
            f"{c['combined/limit_p50']:.3f} x (longer axis's motion + one bus cycle), "
            f"max {c['combined/limit_max']:.3f}; {c['combined/sum_p50']:.3f} x the two motions "
            "one after the other"
        )
        bench.with_target(
            f"{key}: combined-step time p99 / (longer axis's motion + one bus cycle)",
            c["combined/limit_p99"],
            COMBINED_TARGET,
        )
        bench.with_target(
            f"{key}: translation per-step max |error|",
            figures[key]["step_err_max_mm"],
            0.032,
            unit=" mm",
        )
    return bench


def _key(profile: str, window: int, windows: list[int]) -> str:
    """A figure's name: the profile, with its window when several are compared."""
    return profile if windows == [1] else f"{profile}@w{window}"

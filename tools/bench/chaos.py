"""`rcs bench chaos`: the chaos suite at full size (tools/chaos), every safety figure beside
its target. The same scenarios run smaller in `tests/test_chaos.py`, which asserts what must
hold on any machine; the timing targets live only here."""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tools.bench import BenchResult
from tools.chaos import safety, scenarios
from tools.chaos.fuzz import fuzz

NAME = "chaos"
DESCRIPTION = (
    "link cuts (windows 1, 2), kill -9, lock-out, replay, flood, fuzz, soak, plaintext on a "
    "wildcard, wedge, e-stop under floods, zero in an outage, upload attacks, motion attacks, "
    "with targets"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--cuts", type=int, default=200, help="random link cuts")
    parser.add_argument("--kills", type=int, default=10, help="kill -9 of the slave")
    parser.add_argument("--fuzz-frames", type=int, default=1_000_000, help="fuzzed frames")
    parser.add_argument("--soak-runs", type=int, default=20, help="loopback runs in the soak")
    parser.add_argument(
        "--flood-runs", type=int, default=6, help="master runs of the interleaved monitor flood"
    )
    parser.add_argument("--stops", type=int, default=20, help="e-stops sent under the floods")
    parser.add_argument(
        "--only", default="", help=f"comma-separated scenarios to run, of {', '.join(SCENARIOS)}"
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the random cuts, kills and fuzz"
    )


Rows = list[dict[str, Any]]
LT_S = scenarios.LINK_TIMEOUT_S


#: one figure of a scenario: (what, value, target, whether the value meets it)
Figure = tuple[str, Any, str, bool]


def _rows(scenario: str, *figures: Figure) -> Rows:
    """A scenario's rows, each figure beside its target and its verdict."""
    return [
        {
            "scenario": scenario,
            "figure": figure,
            "value": value,
            "target": target,
            "verdict": "met" if met else "NOT MET",
        }
        for figure, value, target, met in figures
    ]


def _exactly_once(r: dict[str, Any], note: str = "") -> Figure:
    """The link cuts' steps executed twice and lost, in one figure: both must be none."""
    return (
        f"steps executed twice / lost{note}",
        f"{r['executed_twice']} / {r['lost_steps']}",
        "0 / 0",
        r["executed_twice"] == 0 and r["lost_steps"] == 0,
    )


def _travel_gap(r: dict[str, Any]) -> Figure:
    """How far the slave's travel after the link cuts is from the master's."""
    gap_mm = r["travel_gap_mm"]
    return (
        "|slave travel - master travel| mm",
        round(gap_mm, 4),
        "< 0.1 (carriage error)",
        gap_mm < 0.1,
    )


def _cuts(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.link_cuts(work, cuts=args.cuts, seed=args.seed)
    return r, _rows(
        "link cuts",
        (
            "cuts (mid-frame / after step / mid-ack)",
            "{} ({mid_frame}/{after_step}/{mid_ack})".format(r["cuts"], **r["cuts_by_mode"]),
            f">= {args.cuts}",
            r["cuts"] >= args.cuts,
        ),
        ("steps executed twice", r["executed_twice"], "0", r["executed_twice"] == 0),
        ("steps lost", r["lost_steps"], "0", r["lost_steps"] == 0),
        _travel_gap(r),
    )


def _cuts_w2(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.link_cuts(work, cuts=args.cuts, seed=args.seed, window=2, velocity_mm_s=20.0)
    return r, _rows(
        "link cuts, window 2",
        (
            "cuts / with a step queued (dropped, resent)",
            f"{r['cuts']} / {r['queued_dropped']}",
            f">= {args.cuts} / > 0",
            r["cuts"] >= args.cuts and r["queued_dropped"] > 0,
        ),
        _exactly_once(r),
    )


def _cuts_combined(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.link_cuts(work, cuts=args.cuts, seed=args.seed, rotate=True, strokes=2)
    return r, _rows(
        "link cuts, combined steps",
        (
            "cuts during combined steps / combined steps",
            f"{r['combined_cuts']} / {r['combined_steps']}",
            f">= {args.cuts} / > 0",
            r["combined_cuts"] >= args.cuts and r["combined_steps"] > 0,
        ),
        _exactly_once(r, " (translation)"),
        (
            "rotation lost / |slave - master| (deg)",
            f"{r['lost_rotation_deg']:.4f} / {r['rotation_gap_deg']:.4f}",
            "< 0.05 / < 0.5",
            r["lost_rotation_deg"] < 0.05 and r["rotation_gap_deg"] < 0.5,
        ),
        _travel_gap(r),
    )


def _kill_slave(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.kill_slave(work, kills=args.kills, seed=args.seed)
    excess = [res - rst for res, rst in zip(r["resume_after_kill_s"], r["restart_s"], strict=False)]
    worst = max(excess) if excess else float("inf")
    gap = abs(r["drive_travel_mm"] - r["executed_mm"])
    return r, _rows(
        "kill -9 slave",
        (
            "kills survived (master came back)",
            f"{len(r['resume_after_kill_s'])}/{r['kills']}",
            f"{args.kills}/{args.kills}",
            len(r["resume_after_kill_s"]) == r["kills"] == args.kills,
        ),
        (
            "resume after restart, worst (s)",
            round(worst, 3),
            f"<= link timeout {LT_S} + 0.5 backoff",
            worst <= LT_S + 0.5,
        ),
        (
            "slave position = drive position (mm)",
            round(abs(r["slave_final_mm"] - r["drive_final_mm"]), 4),
            "< 0.001",
            abs(r["slave_final_mm"] - r["drive_final_mm"]) < 1e-3,
        ),
        (
            "drive travel - acked travel (mm)",
            round(gap, 3),
            f"<= {r['kills']} in-flight steps of 1 mm",
            gap <= r["kills"] * 1.0 + 0.1,
        ),
    )


def _kill_master(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.kill_master(work, seed=args.seed)
    return r, _rows(
        "kill -9 master",
        (
            "kill to halt (s)",
            round(r["kill_to_halt_s"], 3),
            f"<= link timeout {LT_S} + one poll 0.02",
            r["kill_to_halt_s"] <= LT_S + 0.02,
        ),
    )


def _kill_master_combined(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.kill_master(work, seed=args.seed, rotate=True)
    return r, _rows(
        "kill -9 master, combined step",
        (
            "kill to halt (s) / steps combined",
            f"{r['kill_to_halt_s']:.3f} / {r['combined_fraction']:.0%}",
            f"<= link timeout {LT_S} + one poll 0.02 / > 90%",
            r["kill_to_halt_s"] <= LT_S + 0.02 and r["combined_fraction"] > 0.9,
        ),
        (
            "moved after the halt (mm / deg)",
            f"{r['moved_after_halt_mm']:.4f} / {r['moved_after_halt_deg']:.4f}",
            "0 / 0",
            r["moved_after_halt_mm"] == 0 and r["moved_after_halt_deg"] == 0,
        ),
    )


def _kill_master_w2(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.kill_master_lookahead(work, seed=args.seed)
    dropped = r["dropped_seqs"][0] if r["dropped_seqs"] else None
    return r, _rows(
        "kill -9 master, window 2",
        (
            "queued step started (drive moves - steps before it)",
            "dropped" if dropped is None else r["drive_moves"] - (dropped - 1),
            "0",
            dropped is not None and r["drive_moves"] == dropped - 1,
        ),
        (
            "moved after the kill (mm)",
            round(r["moved_after_kill_mm"], 3),
            "<= the rest of one 5 mm step",
            r["moved_after_kill_mm"] <= 5.05,
        ),
    )


def _lockout(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.lockout(work)
    return r, _rows(
        "silent Hello + 200 idle",
        (
            "real master admitted after (s)",
            round(r["admitted_after_s"], 3),
            f"<= link timeout {LT_S} + 1",
            r["admitted_after_s"] <= LT_S + 1.0,
        ),
    )


def _replay(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.replay(work)
    return r, _rows("replay of session X after Y", ("moves", r["moves"], "0", r["moves"] == 0))


def _flood(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.monitor_flood_interleaved(work, runs=args.flood_runs)
    return r, _rows(
        "monitor flood (4)",
        (
            f"step overhead p99 flood / quiet, paired step by step (on/off every 10 "
            f"steps; {r['steps_quiet']} / {r['steps_flood']} steps over {r['runs']} runs; "
            f"per run {' '.join(f'{x:.2f}' for x in r['ratio_p99_runs'])})",
            round(r["ratio_p99"], 3),
            "<= 1.5",
            r["ratio_p99"] <= 1.5,
        ),
        ("drive faults", r["drive_faults"], "0", r["drive_faults"] == 0 and not r["fault"]),
    )


def _fuzz(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    f = fuzz(args.fuzz_frames, seed=args.seed).to_dict()
    return f, _rows(
        "fuzz",
        ("frames", f["frames"], f">= {args.fuzz_frames}", f["frames"] >= args.fuzz_frames),
        ("exceptions escaping", f["escaped"], "0", f["escaped"] == 0),
        ("bad values executed", f["bad_executed"], "0", f["bad_executed"] == 0),
        (
            "resident memory growth (KiB)",
            f["rss_growth_kib"],
            "< 2048 (flat)",
            f["rss_growth_kib"] < 2048,
        ),
    )


def _soak(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = scenarios.soak(work, runs=args.soak_runs)
    return r, _rows(
        "soak",
        (
            "master runs exited 0",
            sum(c == 0 for c in r["master_exits"]),
            str(args.soak_runs),
            all(c == 0 for c in r["master_exits"]),
        ),
        ("slave descriptors last - first", r["slave_fd_growth"], "0", r["slave_fd_growth"] <= 0),
        (
            "slave RSS last - first (KiB)",
            r["slave_rss_growth_kib"],
            "< 4096",
            r["slave_rss_growth_kib"] < 4096,
        ),
        (
            "master peak RSS first / last (KiB)",
            f"{r['master_peak_rss_kib_first']} / {r['master_peak_rss_kib_last']}",
            "last <= first + 4096",
            r["master_peak_rss_kib_last"] <= r["master_peak_rss_kib_first"] + 4096,
        ),
    )


def _plaintext(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = safety.plaintext_wildcard(work)
    return r, _rows(
        "plaintext on '' and 0.0.0.0",
        (
            "refused in one line / started listening",
            f"{r['refused']}/{len(r['hosts'])} / {r['started']}",
            f"{len(r['hosts'])}/{len(r['hosts'])} / 0",
            r["refused"] == len(r["hosts"]) and r["started"] == 0,
        ),
    )


def _wedge(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = safety.wedge(work, rounds=5)
    return r, _rows(
        "Step + violation in one write",
        (
            f"wedged slaves ({', '.join(r['violations'])}, x5)",
            f"{r['wedged']}/{r['tries']}",
            "0",
            r["wedged"] == 0,
        ),
        (
            "to a new master admitted, worst (s)",
            round(r["recovered_worst_s"], 3),
            f"<= link timeout {LT_S} + 1",
            r["recovered_worst_s"] <= LT_S + 1.0,
        ),
    )


def _estop_flood(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = safety.estop_flood(work, stops=args.stops)
    return r, _rows(
        "e-stop, 4 monitors flooding + 4 idle admins",
        (
            "stop / reset / status answered",
            f"{r['stops_answered']} / {r['resets_answered']} / {r['statuses_answered']}",
            f"{r['stops']} each",
            r["stops_answered"] == r["resets_answered"] == r["statuses_answered"] == r["stops"],
        ),
        (
            "stop latency p50 / max (ms, request to the slave's stop)",
            f"{r['stop_latency_ms_p50']:.1f} / {r['stop_latency_ms_max']:.1f}",
            "max <= 100",
            r["stop_latency_ms_max"] <= 100.0,
        ),
    )


def _zero_outage(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = safety.zero_outage(work)
    return r, _rows(
        "rcs zero during a master outage",
        (
            "refused while the session may resume",
            f"{r['refused']}/{r['tries']}",
            f"{r['tries']}/{r['tries']}",
            r["refused"] == r["tries"],
        ),
    )


def _upload(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    r = safety.upload_attacks(work)
    return r, _rows(
        "upload: id ../x, /abs, id/../../x",
        (
            "refused / files written outside the store",
            f"{r['traversal_refused']}/{r['traversal_ids']} / {r['files_outside_store']}",
            f"{r['traversal_ids']}/{r['traversal_ids']} / 0",
            r["traversal_refused"] == r["traversal_ids"] and r["files_outside_store"] == 0,
        ),
    ) + _rows(
        "upload: hostile model (predicts no motion)",
        (
            "stored",
            r["hostile_stored"],
            "False (refused by the validation set)",
            not r["hostile_stored"],
        ),
    )


def _motion(work: Path, args: argparse.Namespace) -> tuple[dict[str, Any], Rows]:
    """The motion attacks (tools/chaos/motion.py): how far the carriage went beyond what was
    commanded or allowed, and how long until the fault latched."""
    from slave_daemon.config import translation_limits
    from tools.chaos import motion

    limits = translation_limits().limits()
    figs = {f.name: f for f in motion.run_all()}
    beyond, poisoned = figs["carriage beyond a limit"], figs["poisoned session state"]
    hostile, home = figs["hostile model"], figs["home with the clamp open"]
    fault_s = hostile.time_to_fault_s
    return {name: vars(f) for name, f in figs.items()}, _rows(
        "carriage beyond a limit (model at its full correction)",
        (
            "mm past the soft maximum (limit's tolerance)",
            round(beyond.beyond_mm, 4),
            f"<= {limits.tolerance_mu:g}",
            beyond.beyond_mm <= limits.tolerance_mu + 1e-9,
        ),
    ) + _rows(
        "poisoned session state (a master off the slave's frame, then an honest one)",
        (
            "mm moved beyond the honest master's command",
            round(poisoned.beyond_mm, 4),
            "0 (< 1e-6)",
            abs(poisoned.beyond_mm) < 1e-6 and poisoned.fault == "NONE",
        ),
    ) + _rows(
        "hostile model (correction always at its bound)",
        (
            "mm beyond the following-error limit / latched fault",
            f"{hostile.beyond_mm:.4f} / {hostile.fault}",
            "0 / FOLLOWING_ERROR",
            hostile.beyond_mm == 0.0 and hostile.fault == "FOLLOWING_ERROR",
        ),
        (
            "time from the first step to the latched fault (s, scaled clock)",
            round(fault_s, 3) if fault_s is not None else "never",
            "latched",
            fault_s is not None,
        ),
    ) + _rows(
        "rcs home with the tool clamp open",
        ("mm moved", round(home.moved_mm, 4), "0", home.moved_mm == 0.0),
    )


#: the scenarios `--only` picks from, in the order they run: each runs in its own folder and
#: gives its figures and its rows
SCENARIOS: dict[str, Callable[[Path, argparse.Namespace], tuple[dict[str, Any], Rows]]] = {
    "cuts": _cuts,
    "cuts-w2": _cuts_w2,
    "cuts-combined": _cuts_combined,
    "kill-slave": _kill_slave,
    "kill-master": _kill_master,
    "kill-master-combined": _kill_master_combined,
    "kill-master-w2": _kill_master_w2,
    "lockout": _lockout,
    "replay": _replay,
    "flood": _flood,
    "fuzz": _fuzz,
    "soak": _soak,
    "plaintext": _plaintext,
    "wedge": _wedge,
    "estop-flood": _estop_flood,
    "zero-outage": _zero_outage,
    "upload": _upload,
    "motion": _motion,
}


def run(args: argparse.Namespace) -> BenchResult:
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    if unknown := sorted(only - set(SCENARIOS)):
        raise SystemExit(f"rcs bench chaos: unknown scenarios {unknown}; known: {list(SCENARIOS)}")
    rows: Rows = []
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="rcs-chaos-") as tmp:
        for name, scenario in SCENARIOS.items():
            if not only or name in only:
                figures[name.replace("-", "_")], scenario_rows = scenario(Path(tmp) / name, args)
                rows += scenario_rows
    return BenchResult(
        NAME,
        rows,
        figures=figures,
        notes=["timing rows depend on the machine"],
    )

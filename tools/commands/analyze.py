"""`rcs analyze STEPLOG.csv [--axis AXIS] [--baseline PLANT.json] [--json | --json-out OUT.json]
[--out DIR]`, and `rcs analyze --paper`: the discrepancy analysis (see docs/analysis.md).

`--axis rotation` analyses the log's rotation rows: the library is unit-generic, so the fit is
the translation's, run in degrees; what this command reports says so (parameter names in
degrees in OUT.json, `deg` in the summary and the report), and the plant file it writes holds
the result as its `rotation` section."""

from __future__ import annotations

import argparse
import contextlib
import re
import sys
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from firmware_shims.world.plant import PlantSpec
    from tools.analysis.schema import AnalysisOut

from tools.commands import add_json_options, add_out_option, json_targets, require

AXES = ("translation", "rotation")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("analyze", help="find what the plant model gets wrong and extend it")
    p.add_argument("steplog", nargs="?", help="step log CSV (omit with --paper)")
    p.add_argument(
        "--axis",
        choices=AXES,
        default="translation",
        help="which axis's rows to analyse (rotation: in degrees, against the plant file's "
        "rotation section)",
    )
    p.add_argument(
        "--baseline", help="plant file to analyse against (default: paper Eq. 5, sigma fitted)"
    )
    add_json_options(p, "the machine-readable result")
    add_out_option(
        p, "directory for report.md, PNG plots and the plant file", aliases=("--report",)
    )
    p.add_argument(
        "--plant-out",
        help="where to write the extended (or calibrated) plant file "
        "(default: OUT/extended_plant.json)",
    )
    p.add_argument(
        "--paper",
        action="store_true",
        help="calibrate against the paper's measurements (tools/data)",
    )
    p.add_argument("--folds", type=int, default=5, help="blocked CV folds (by run)")
    p.add_argument("--bootstrap", type=int, default=60, help="bootstrap replicates for CIs")
    p.add_argument("--seed", type=int, default=0, help="random seed (bootstrap, folds)")
    p.add_argument("--no-plots", action="store_true", help="markdown report only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    to_stdout, json_out = json_targets(args, "rcs analyze")
    args.json_out, args.report = json_out, args.out  # the names tools/analysis reads
    if args.out and not args.no_plots:
        require("matplotlib")
    if args.paper and args.axis != "translation":
        print("rcs analyze: --paper is the paper's translation, no rotation", file=sys.stderr)
        return 2
    if args.paper:
        from tools.analysis.paper import run_paper

        if not to_stdout:
            return run_paper(args)
        with tempfile.TemporaryDirectory() as tmp:  # JSON on stdout, the summary on stderr
            args.json_out = args.json_out or str(Path(tmp) / "paper.json")
            with contextlib.redirect_stdout(sys.stderr):
                code = run_paper(args)
            print(Path(args.json_out).read_text(encoding="utf-8"), end="")
        return code
    if not args.steplog:
        print("rcs analyze: a STEPLOG.csv is needed (or --paper)", file=sys.stderr)
        return 2
    if not (to_stdout or args.json_out or args.report):
        print("rcs analyze: give --json, --json-out OUT.json and/or --out DIR", file=sys.stderr)
        return 2
    try:
        out = analyze_steplog(
            Path(args.steplog),
            axis=args.axis,
            baseline=args.baseline,
            json_out=Path(args.json_out) if args.json_out else None,
            report_dir=Path(args.report) if args.report else None,
            plant_out=Path(args.plant_out) if args.plant_out else None,
            folds=args.folds,
            bootstrap=args.bootstrap,
            seed=args.seed,
            plots=not args.no_plots,
            progress=not args.no_progress,
        )
    except ValueError as exc:  # a step log or plant file that cannot be read, or analysed
        print(f"rcs analyze: {exc}", file=sys.stderr)
        return 2
    if to_stdout:
        print(out.model_dump_json(indent=2))
        return 0
    print_summary(out, unit=out.settings.get("unit", "mm"))
    return 0


def analyze_steplog(
    steplog: Path,
    *,
    baseline: str | None = None,
    json_out: Path | None = None,
    report_dir: Path | None = None,
    plant_out: Path | None = None,
    folds: int = 5,
    bootstrap: int = 60,
    seed: int = 0,
    plots: bool = True,
    progress: bool = True,
    axis: str = "translation",
) -> AnalysisOut:
    """The analysis of one axis of a step log as a library call (`rcs analyze`,
    `rcs calibrate`): the result, written as JSON to `json_out`, the report with its plots to
    `report_dir`, and the extended plant to `plant_out` (default:
    REPORT_DIR/extended_plant.json). A step log or baseline that cannot be read, a log too
    small to analyse, or a fit that is no plant of its axis (written to OUT.json and the report
    all the same), raises `ValueError`."""
    from tqdm import tqdm

    # no monitor thread beside the bar: the analysis forks its workers only from a
    # process without other threads (tools/analysis/parallel.py)
    tqdm.monitor_interval = 0

    from firmware_shims.world.plant import AXIS_UNITS, load_plant
    from protocol.steplog import read_steplog
    from tools.analysis.core import analyze
    from tools.analysis.data import StepData
    from tools.analysis.report import to_out, write_report

    unit = AXIS_UNITS[axis]
    cols = read_steplog(steplog, axis=axis)
    if cols["run"].size == 0:
        raise ValueError(f"{steplog}: no {axis} steps in the log")
    data = StepData.from_columns(cols)
    base_file = load_plant(baseline) if baseline else None
    base = base_file.axis(axis) if base_file else None
    bar = tqdm(
        total=None, desc="analyze", unit="fit", file=sys.stderr, disable=not progress, leave=False
    )

    def step(msg: str) -> None:
        bar.set_postfix_str(msg, refresh=False)
        bar.update(1)

    try:
        res = analyze(data, base, k_folds=folds, n_boot=bootstrap, seed=seed, progress=step)
    finally:
        bar.close()
    plant_out = plant_out or (report_dir / "extended_plant.json" if report_dir else None)
    plant = res.extended_plant.model_copy(
        update={
            "description": f"extended by rcs analyze from {steplog}"
            + ("" if axis == "translation" else f" ({axis})"),
            "provenance": {
                "steplog": str(steplog),
                **({} if axis == "translation" else {"axis": axis}),
                "n_runs": data.n_runs,
                "n_steps": data.n_steps,
                "effects": [e.name for e in res.effects],
            },
        }
    )
    settings = {"folds": folds, "bootstrap": bootstrap, "seed": seed, "baseline": baseline}
    if axis != "translation":
        settings |= {"axis": axis, "unit": unit}
    refused = ""
    try:
        plant = _as_axis(plant, axis, base_file)
    except ValueError as exc:  # reported beside what was found, then raised
        refused = settings["plant_refused"] = str(exc)
        plant_out = None
    if plant_out:
        plant_out.parent.mkdir(parents=True, exist_ok=True)
        plant.dump(plant_out)
    out = to_out(res, str(steplog), str(plant_out) if plant_out else None, settings)
    if json_out:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(_named_in(out, unit).model_dump_json(indent=2) + "\n", "utf-8")
    if report_dir:
        write_report(res, out, report_dir, plots=plots)
        if unit != "mm":
            md = report_dir / "report.md"
            md.write_text(
                f"Axis: {axis}; every value is in {unit} (the axis's machine unit).\n\n"
                + in_unit(md.read_text(encoding="utf-8"), unit),
                encoding="utf-8",
            )
    if refused:
        found = f"; what was found: {json_out}" if json_out else ""
        raise ValueError(f"{refused} (no plant file written{found})")
    return _named_in(out, unit)


def _as_axis(found: PlantSpec, axis: str, base_file: PlantSpec | None) -> PlantSpec:
    """The plant file `rcs analyze` writes: translation's result as it is; another axis's as
    that axis's section of the baseline's file (of an ideal translation without one), checked
    against that axis's bounds (a fit beyond them is one `ValueError` line)."""
    from pydantic import ValidationError

    from firmware_shims.world.plant import PlantSpec

    if axis == "translation":
        return found
    outer = base_file or PlantSpec(description=found.description)
    plant = outer.model_copy(
        update={"rotation": found, "description": found.description, "provenance": found.provenance}
    )
    try:
        return PlantSpec.model_validate_json(plant.model_dump_json())
    except ValidationError as exc:
        why = str(exc.errors()[0]["msg"]).removeprefix("Value error, ")
        raise ValueError(f"the {axis} fit is no {axis} plant: {why}") from None


def _named_in(out: AnalysisOut, unit: str, back: bool = False) -> AnalysisOut:
    """OUT.json with the effects' parameter names in `unit` (`gap_mm` → `gap_deg`; `back`:
    the library's names again)."""
    if unit == "mm":
        return out
    from firmware_shims.world.plant.effects import library_name, unit_name

    rename = library_name if back else unit_name

    def names(d: dict) -> dict:
        return {rename(k, unit): v for k, v in d.items()}

    effects = [
        e.model_copy(update={"params": names(e.params), "ci95": names(e.ci95)}) for e in out.effects
    ]
    rejected = [r.model_copy(update={"params": names(r.params)}) for r in out.rejected]
    return out.model_copy(update={"effects": effects, "rejected": rejected})


def in_unit(text: str, unit: str) -> str:
    """Text written in mm, in `unit`: `mm` → `deg`, `/m` → `/kdeg`, `gap_mm` → `gap_deg`."""
    if unit == "mm":
        return text
    from firmware_shims.world.plant import unit_name

    text = re.sub(
        r"\b[a-z0-9]+(?:_[a-z0-9]+)*_(?:mm|m)(?:_[a-z0-9]+)*\b",
        lambda m: unit_name(m.group(0), unit),
        text,
    )
    text = re.sub(r"(?<![A-Za-z])mm(?![A-Za-z])", unit, text)
    return re.sub(r"/m\b", f"/k{unit}", text)


def print_summary(out: AnalysisOut, unit: str = "mm") -> None:
    """The console summary: effects with units and 95 % intervals, held-out gain, what remains
    (in `unit`, the analysed axis's machine unit)."""
    with contextlib.redirect_stdout(_Converted(sys.stdout, unit)):
        _summary(_named_in(out, unit, back=True))  # rendered in mm, converted as written


class _Converted:
    """A text stream that writes what it is given in `unit` (`in_unit`)."""

    def __init__(self, inner: TextIO, unit: str) -> None:
        self.inner, self.unit = inner, unit

    def write(self, text: str) -> int:
        return self.inner.write(in_unit(text, self.unit))

    def flush(self) -> None:
        self.inner.flush()


def _summary(out: AnalysisOut) -> None:
    from tools.analysis.report import effect_line

    sch = out.scheme
    assert sch is not None
    print(f"{out.n_runs} runs, {out.n_steps} steps; held out: {sch.description}")
    if out.effects:
        print("effects (95 % intervals):")
        for e in out.effects:
            print(f"  {effect_line(e)}")
    elif out.rejected or out.unexplained:
        print("effects: none accepted as a cause (see below)")
    else:
        print("effects: none (the baseline is not rejected)")
    df = "Gaussian" if out.noise.df is None else f"Student-t df {out.noise.df:.3g}"
    print(f"noise: sigma {out.noise.sigma_mm:.3g} mm ({df})")
    b, x = out.baseline, out.extended
    print(
        f"held out, baseline → extended: RMSE {b.rmse_mm:.3g} → {x.rmse_mm:.3g} mm, "
        f"NLL/step {b.nll_per_step:.3g} → {x.nll_per_step:.3g} nats, W1 "
        f"{b.wasserstein_mm:.3g} → {x.wasserstein_mm:.3g} mm, end-of-run error "
        f"{b.end_error_rmse_mm:.3g} → {x.end_error_rmse_mm:.3g} mm RMS"
    )
    for r in out.rejected:
        print(f"not accepted: {r.effect}: {r.reason}")
    for t in out.indistinguishable:
        print(
            f"indistinguishable on this log: {', '.join(t.effects)} (held-out gains within "
            f"{abs(t.gain_difference_nats):.3g} nats, z {t.z:.2g}; {t.chosen} kept); "
            f"{t.separate_by}"
        )
    if out.unexplained:
        print("unexplained: true")
        for u in out.unexplained_detail:
            p = "" if u.p_value is None else f" (p={u.p_value:.2g})"
            print(
                f"  {u.diagnostic}{p} against {u.variable}; closest library effect "
                f"{u.closest_effect or 'none'}: {u.why_not}"
            )
    else:
        print("unexplained: false")

"""Run `analyze` on the hidden-effect set's logs (written as CSV and read back, as
`rcs analyze` would) and judge each."""

from __future__ import annotations

import tempfile
from pathlib import Path

from tools.analysis.hidden.cases import Case, Verdict, judge


def analyse_case(case: Case, n_boot: int = 20) -> Verdict:
    from protocol.steplog import read_steplog, write_steplog
    from tools.analysis.core import analyze
    from tools.analysis.data import StepData

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "steplog.csv"
        write_steplog(path, case.columns())
        data = StepData.from_columns(read_steplog(path, axis=case.axis))
    res = analyze(data, n_boot=n_boot, seed=0)
    effects = {e.name: dict(e.params) for e in res.effects}
    return judge(case, effects, res.unexplained)

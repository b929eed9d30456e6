"""OUT.json of `rcs analyze`: validated at the boundary so consumers can rely on its shape."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class EffectReport(_M):
    name: str
    params: dict[str, float]
    ci95: dict[str, tuple[float, float]]


class Metrics(_M):
    """Held-out (blocked by run) figures of one model."""

    rmse_mm: float = Field(description="RMS of measured minus predicted per-step displacement")
    mae_mm: float
    nll_per_step: float = Field(description="negative log-likelihood per step, nats")
    wasserstein_mm: float = Field(description="W1 between simulated and measured d − u")
    ks: float = Field(description="Kolmogorov–Smirnov statistic, same samples")
    end_error_rmse_mm: float = Field(description="RMS end-of-run position error, open loop")
    n_steps: int
    n_runs: int


class Noise(_M):
    sigma_mm: float
    df: float | None


class Scheme(_M):
    """How the analysis held data out: whole runs, or blocks of steps within runs (short logs)."""

    cv: str = Field(description="'runs' or 'blocks_within_runs'")
    n_units: int = Field(description="independent units held out and resampled")
    steps_per_unit: int
    folds: int
    bootstrap: str
    interval_widening: float = Field(
        description="intervals widened by t(0.975, n_units−1)/z(0.975): fewer units, wider"
    )
    description: str


class Unexplained(_M):
    """Structure the accepted model leaves: which diagnostic shows it against which variable,
    the library effect that came closest, and why it was not accepted."""

    diagnostic: str
    variable: str
    p_value: float | None
    closest_effect: str | None
    why_not: str


class RejectedEffect(_M):
    effect: str
    params: dict[str, float]
    reason: str
    heldout_gain_nats: float
    z: float


class Indistinguishable(_M):
    """Candidates this log cannot tell apart: held-out gains within their standard error."""

    effects: list[str]
    chosen: str
    gain_difference_nats: float
    z: float
    separate_by: str


class AnalysisOut(_M):
    steplog: str
    n_steps: int
    n_runs: int
    effects: list[EffectReport]
    noise: Noise
    baseline: Metrics
    extended: Metrics
    gain: dict[str, float]
    unexplained: bool
    unexplained_by: list[str]
    unexplained_detail: list[Unexplained] = Field(default_factory=list)
    rejected: list[RejectedEffect] = Field(default_factory=list)
    indistinguishable: list[Indistinguishable] = Field(default_factory=list)
    scheme: Scheme | None = None
    run_labels: list[str] = Field(default_factory=list)
    diagnostics_baseline: dict[str, float]
    diagnostics_extended: dict[str, float]
    selection: list[dict[str, Any]]
    plant_file: str | None = None
    settings: dict[str, Any] = Field(default_factory=dict)

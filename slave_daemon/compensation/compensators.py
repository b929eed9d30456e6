"""The predictive compensators: a predictor (learned or physics) plus a rule (the paper's or
the inversion), an optional feedback trim, and the bound on every correction."""

from __future__ import annotations

import abc
import math
from pathlib import Path

import numpy as np
import structlog

from slave_daemon.compensation import CompensationConfig, Compensator, StepContext
from slave_daemon.compensation.features import FeatureWindow

log = structlog.get_logger("slave.compensation")

#: the bracketing search: candidate steps per grid, and how many times it narrows
BRACKET_N = 33
BRACKET_ROUNDS = 3
#: the inversion of a prediction's cheap share (the plant): iterations at most per solve
CHEAP_ITERATIONS_N = 6
#: the learned share's first chord: its length (a tangent at the first guess)
CHORD_MM = 0.02


class Predictor(abc.ABC):
    """Predicts the slave's displacement for candidate sent steps, given the run so far."""

    model_id: str = ""

    @abc.abstractmethod
    def predict(self, ctx: StepContext, u_mm: np.ndarray) -> np.ndarray: ...

    def predict_one(self, ctx: StepContext, u_mm: float) -> float:
        """`predict` of one candidate (what the inversion's iterations ask, several times a
        step): predictors override it with a path that builds no arrays, same numbers."""
        return float(self.predict(ctx, np.array([u_mm]))[0])

    def has_learned_share(self) -> bool:
        """Whether this step's prediction is `cheap_one + learned_one`, the learned model's
        share costly (one run) and smooth in the step; if not, the inversion iterates on
        `predict_one`."""
        return False

    def learned_two(self, ctx: StepContext, u_a_mm: float, u_b_mm: float) -> tuple[float, float]:
        """`learned_one` of two candidates in one batched run (≈ 2 µs more than one)."""
        return self.learned_one(ctx, u_a_mm), self.learned_one(ctx, u_b_mm)

    def cheap_one(self, ctx: StepContext, u_mm: float) -> float:
        """The share of `predict_one` that costs a fraction of a learned model's run."""
        return self.predict_one(ctx, u_mm)

    def learned_one(self, ctx: StepContext, u_mm: float) -> float:
        """The learned model's share of `predict_one` (one run)."""
        return 0.0

    def applies(self, ctx: StepContext, u_mm: float) -> bool:
        return True

    def observe(self, ctx: StepContext, sent_mm: float, measured_mm: float) -> None:  # noqa: B027
        pass

    def reset(self) -> None:  # noqa: B027
        pass


class IdentityPredictor(Predictor):
    """The slave does what it is told: both rules then send the (trimmed) command."""

    def predict(self, ctx: StepContext, u_mm: np.ndarray) -> np.ndarray:
        return np.asarray(u_mm, dtype=float)

    def predict_one(self, ctx: StepContext, u_mm: float) -> float:
        return float(u_mm)


class OnnxPredictor(Predictor):
    def __init__(self, path: str | Path) -> None:
        from slave_daemon.compensation.onnx import OnnxModel

        self.model = OnnxModel(path)
        self.model_id = self.model.model_id
        self.window = FeatureWindow()
        self.out_of_domain_n = 0
        self._input = self.model.window_one.data.cast("B")  # its bound inputs, as bytes
        self._input_two = self.model.window_two.data.cast("B")

    def predict(self, ctx: StepContext, u_mm: np.ndarray) -> np.ndarray:
        return self.model.predict(self.window.windows(np.asarray(u_mm), ctx.master_v_mu_s))

    def predict_one(self, ctx: StepContext, u_mm: float) -> float:
        self.window.fill(self._input, u_mm, ctx.master_v_mu_s)
        return self.model.predict_one()

    # the learned share is what the model adds to the step (`u + share`): smooth in the step
    def has_learned_share(self) -> bool:
        return True

    def learned_two(self, ctx: StepContext, u_a_mm: float, u_b_mm: float) -> tuple[float, float]:
        self.window.fill_two(self._input_two, u_a_mm, u_b_mm, ctx.master_v_mu_s)
        y_a, y_b = self.model.predict_two()
        return y_a - u_a_mm, y_b - u_b_mm

    def cheap_one(self, ctx: StepContext, u_mm: float) -> float:
        return u_mm

    def learned_one(self, ctx: StepContext, u_mm: float) -> float:
        return self.predict_one(ctx, u_mm) - u_mm

    def applies(self, ctx: StepContext, u_mm: float) -> bool:
        if self.model.in_domain(u_mm, ctx.master_v_mu_s):
            return True
        self.out_of_domain_n += 1
        if self.out_of_domain_n == 1 or self.out_of_domain_n % 100 == 0:
            log.warning(
                "step_outside_model_domain",
                u_mm=u_mm,
                v_mm_s=ctx.master_v_mu_s,
                count=self.out_of_domain_n,
                domain=self.model.domain,
                hint="the step is sent uncompensated; train on data that covers it",
            )
        return False

    def observe(self, ctx: StepContext, sent_mm: float, measured_mm: float) -> None:
        self.window.push(sent_mm, ctx.master_v_mu_s, measured_mm)

    def reset(self) -> None:
        self.window.reset()


class PhysicsPredictor(Predictor):
    """The inversion's predictor on a plant file; with `residual`, plus a learned model of what
    that plant gets wrong (an artefact trained on `measured − plant prediction`, predicting it
    as `u + residual`): the identified physics kept, the rest learned. Outside the learned
    model's training domain the plant alone predicts."""

    def __init__(self, spec, residual: OnnxPredictor | None = None) -> None:  # spec: PlantSpec
        from slave_daemon.compensation.plant_model import PlantPredictor

        self.plant = PlantPredictor(spec)
        self.residual = residual
        self.model_id = residual.model_id if residual is not None else self.plant.model_id
        self.model = residual.model if residual is not None else None  # the artefact, if any
        self._learned_on = residual is not None

    def predict(self, ctx: StepContext, u_mm: np.ndarray) -> np.ndarray:
        p = self.plant.predict(ctx.drive_command_mu, u_mm, ctx.master_v_mu_s, ctx.slave_position_mu)
        if self.residual is not None and self._learned_on:
            u = np.asarray(u_mm, dtype=float)
            p = p + np.where(u != 0, self.residual.predict(ctx, u) - u, 0.0)
        return p

    def predict_one(self, ctx: StepContext, u_mm: float) -> float:
        return self.cheap_one(ctx, u_mm) + self.learned_one(ctx, u_mm)

    def has_learned_share(self) -> bool:
        return self.residual is not None and self._learned_on

    def learned_two(self, ctx: StepContext, u_a_mm: float, u_b_mm: float) -> tuple[float, float]:
        if self.residual is None or not self._learned_on:
            return 0.0, 0.0
        l_a, l_b = self.residual.learned_two(ctx, u_a_mm, u_b_mm)
        return (l_a if u_a_mm != 0 else 0.0), (l_b if u_b_mm != 0 else 0.0)

    def cheap_one(self, ctx: StepContext, u_mm: float) -> float:
        return self.plant.predict_one(
            ctx.drive_command_mu, u_mm, ctx.master_v_mu_s, ctx.slave_position_mu
        )

    def learned_one(self, ctx: StepContext, u_mm: float) -> float:
        if self.residual is None or not self._learned_on or u_mm == 0:
            return 0.0
        return self.residual.predict_one(ctx, u_mm) - u_mm

    def applies(self, ctx: StepContext, u_mm: float) -> bool:
        if self.residual is not None:
            self._learned_on = self.residual.applies(ctx, u_mm)
        return True

    def observe(self, ctx: StepContext, sent_mm: float, measured_mm: float) -> None:
        self.plant.observe(
            ctx.drive_command_mu, sent_mm, ctx.master_v_mu_s, measured_mm, ctx.slave_position_mu
        )
        if self.residual is not None:
            self.residual.observe(ctx, sent_mm, measured_mm)

    def reset(self) -> None:
        self.plant.reset()
        if self.residual is not None:
            self.residual.reset()


def learned_predictor(path: str | Path) -> Predictor:
    """An ONNX artefact's predictor: the learned model alone, or, when its training metadata
    names the plant it is the residual of (`RESIDUAL_OF_PLANT`), that plant plus it."""
    from slave_daemon.compensation.onnx import RESIDUAL_OF_PLANT

    learned = OnnxPredictor(path)
    plant = learned.model.training.get(RESIDUAL_OF_PLANT)
    if plant is None:
        return learned
    # the plant's simulator only where a plant is part of the model (a learned model alone
    # keeps the real path free of the world's modules)
    from firmware_shims.world.plant import PlantSpec

    try:
        spec = PlantSpec.model_validate(plant)
    except Exception as exc:
        raise ValueError(f"compensation model {path}: its plant is not valid: {exc}") from exc
    return PhysicsPredictor(spec, residual=learned)


class PredictiveCompensator(Compensator):
    """`rule` is "paper" (one correction by the prediction's shortfall) or "inverse" (solve
    prediction(u) = desired: secant iterations starting from the paper's step; with a learned
    model, chords of its share around the plant's exact inversion, `_solve_learned`)."""

    def __init__(
        self,
        predictor: Predictor,
        *,
        rule: str,
        feedback: bool,
        max_correction_mm: float,
        iterations_n: int = 4,
        tol_mm: float = 1e-4,
    ) -> None:
        if rule not in ("paper", "inverse"):
            raise ValueError(f"unknown rule {rule!r}")
        self.predictor = predictor
        self.rule = rule
        self.feedback = feedback
        self.max_correction_mm = max_correction_mm
        self.iterations_n = iterations_n
        self.tol_mm = tol_mm
        parts = [p for p in (predictor.model_id, "fb" if feedback else "") if p]
        self.model_id = "+".join(parts)
        self.bounded_n = 0  # steps whose correction hit the bound (visible in tests/status)
        #: the solver's best candidate and its prediction (None: the rule predicted none)
        self._solved: tuple[float, float] | None = None
        #: (context, sent step, its prediction) of this step, for `prediction_of`
        self._made: tuple[StepContext, float, float] | None = None
        #: the last step solved with a learned share, the next one's first guess: what it had
        #: to achieve, the step found, the learned share there and its slope, the cheap slope
        self._last_solved: tuple[float, float, float, float, float] | None = None

    def desired_mm(self, ctx: StepContext) -> float:
        """What this step must achieve: the command, plus (with feedback) the trim, the
        position error measured before it (the slave's commanded position before the step minus
        where the carriage is). The trim is bounded by the axis's following-error limit at
        every step (`ctx.max_trim_mu`) and so over the session, whose commanded position starts
        at the measured one; the sent step stays within `max_correction_mm` of the command."""
        cmd = ctx.cmd_delta_mu
        if not self.feedback or not math.isfinite(ctx.slave_position_mu + ctx.target_mu):
            return cmd
        trim = ctx.target_mu - cmd - ctx.slave_position_mu
        return cmd + min(max(trim, -ctx.max_trim_mu), ctx.max_trim_mu)

    def solve(self, ctx: StepContext, desired: float) -> float:
        """The step to send so that the prediction is `desired`: secant iterations from the
        paper's step (with a learned share: `_solve_learned`), then, where they have not
        converged (a prediction that is flat or jumps, like lost motion below the stiction, or
        bends back, like a cyclic error on top of it), a bracketing search over every step the
        bound allows."""
        p = self.predictor
        self._solved = None
        if self.rule == "paper":
            p0 = p.predict_one(ctx, desired)
            return desired + (desired - p0)
        if p.has_learned_share():
            wanted, best_u, best_p, converged = self._solve_learned(ctx, desired)
        else:
            best_u, best_p, converged = self._secant(ctx, desired)
            wanted = best_u
        if not converged:
            best_u, best_p = self._bracket(ctx, desired, best_u, best_p, abs(best_p - desired))
            wanted = best_u
        self._solved = (best_u, best_p)
        return wanted

    def _secant(self, ctx: StepContext, desired: float) -> tuple[float, float, bool]:
        """Secant iterations on `predict_one` from the paper's step: the best step, its
        prediction, and whether it is within `tol_mm`."""
        p = self.predictor
        u0 = desired
        p0 = p.predict_one(ctx, desired)
        u1 = desired + (desired - p0)  # the paper's rule
        best_u, best_p = u0, p0
        best_e = abs(p0 - desired)
        if best_e < self.tol_mm:
            return best_u, best_p, True
        for _ in range(self.iterations_n):
            p1 = p.predict_one(ctx, u1)
            if abs(p1 - desired) < best_e:
                best_u, best_p, best_e = u1, p1, abs(p1 - desired)
            if best_e < self.tol_mm:
                return best_u, best_p, True
            slope = (p1 - p0) / (u1 - u0) if u1 != u0 else 1.0
            if not 0.1 <= slope <= 10.0:  # flat or inverted model: fall back to a unit slope
                slope = 1.0
            u0, p0, u1 = u1, p1, u1 + (desired - p1) / slope
        return best_u, best_p, False

    def _solve_learned(self, ctx: StepContext, desired: float) -> tuple[float, float, float, bool]:
        """The inversion of a prediction with a learned share (`Predictor.has_learned_share`)
        in fewer runs of the learned model (≈ 16 µs each; the cheap share, a plant, ≈ 3 µs):
        the cheap share is inverted exactly (`_invert_cheap`), the learned share taken as a
        line. The first guess takes the last step's line from its solution (steps alike: the
        answer); the first run predicts the guess and a point `CHORD_MM` beside it at once (the
        tangent there), each further run the solution with the chord through the last two. A
        solution past the bound is predicted at the bound: if that falls short of `desired`,
        the step is held there (where the clamp would send it), its prediction known. Returns
        the step wanted, the best candidate and its prediction, and whether that is within
        `tol_mm` as the secant's (or held at the bound)."""
        p = self.predictor
        last = self._last_solved
        if last is None:  # the learned share guessed 0, the cheap share from the paper's step
            k, target, u_0, slope_c = 0.0, desired, desired, 1.0
        else:  # the last step's tangent of the learned share, from its solution
            desired_p, u_p, l_p, slope_l, slope_c = last
            k, target = slope_l, desired - l_p + slope_l * u_p
            s = slope_c + slope_l
            u_0 = u_p + (desired - desired_p) / (s if 0.1 <= s <= 10.0 else 1.0)
        u_b, c_b, slope_c = self._invert_cheap(ctx, target, k, u_0, p.cheap_one(ctx, u_0), slope_c)
        # the learned share's tangent at u_b: a point CHORD_MM from it, towards the command
        u_a = u_b - math.copysign(CHORD_MM, u_b - desired if u_b != desired else -desired)
        l_a, l_b = p.learned_two(ctx, u_a, u_b)
        tol = self.tol_mm
        best_u, best_p, best_l = u_b, c_b + l_b, l_b
        converged = abs(best_p - desired) < tol
        slope_l = (l_b - l_a) / (u_b - u_a)
        lo = ctx.cmd_delta_mu - self.max_correction_mm
        hi = ctx.cmd_delta_mu + self.max_correction_mm
        for _ in range(self.iterations_n):
            if converged:
                break
            target = desired - l_b + slope_l * u_b  # cheap(u) + slope_l·u: the chord's solution
            u, c, slope_c = self._invert_cheap(ctx, target, slope_l, u_b, c_b, slope_c)
            if u == u_b:
                break
            if lo <= u <= hi:
                l_u = p.learned_one(ctx, u)
            else:  # past the bound, where the step will be held: the prediction at the bound
                edge = min(max(u, lo), hi)
                if edge != u_b:
                    c, l_u = p.cheap_one(ctx, edge), p.learned_one(ctx, edge)
                else:
                    c, l_u = c_b, l_b
                if (c + l_u < desired) == (u > hi):  # the bound gives less than needed
                    self._keep_solved(desired, edge, l_u, slope_l, slope_c)
                    return u, edge, c + l_u, True
                u = edge
                if u == u_b:
                    break
            if abs(c + l_u - desired) < abs(best_p - desired):
                best_u, best_p, best_l = u, c + l_u, l_u
                converged = abs(best_p - desired) < tol
            u_a, l_a, u_b, c_b, l_b = u_b, l_b, u, c, l_u
            slope_l = (l_b - l_a) / (u_b - u_a)
        self._keep_solved(desired, best_u, best_l, slope_l, slope_c)
        return best_u, best_u, best_p, converged

    def _keep_solved(
        self, desired: float, u: float, learned: float, slope_l: float, slope_c: float
    ) -> None:
        """The next step's first guess (its learned share's slope bounded: a guess only)."""
        self._last_solved = (desired, u, learned, min(max(slope_l, -0.5), 0.5), slope_c)

    def _invert_cheap(
        self, ctx: StepContext, target: float, k: float, u: float, c: float, slope: float
    ) -> tuple[float, float, float]:
        """The step with `cheap_one(u) + k·u = target`, to a tenth of `tol_mm`: secant
        iterations from `u`, whose cheap share `c` is known, the first with the cheap share's
        `slope`. Returns the best step found, its cheap share and the last secant slope."""
        cheap = self.predictor.cheap_one
        f = c + k * u - target
        best_e, best_u, best_c = abs(f), u, c
        for _ in range(CHEAP_ITERATIONS_N):
            if best_e < 0.1 * self.tol_mm:
                break
            s = slope + k
            if not 0.1 <= s <= 10.0:  # flat or inverted: a unit slope, as the secant does
                s = 1.0
            u1 = u - f / s
            if u1 == u:
                break
            c1 = cheap(ctx, u1)
            slope = (c1 - c) / (u1 - u)
            u, c, f = u1, c1, c1 + k * u1 - target
            if abs(f) < best_e:
                best_e, best_u, best_c = abs(f), u, c
        return best_u, best_c, slope

    def _bracket(
        self, ctx: StepContext, desired: float, best_u: float, best_p: float, best_e: float
    ) -> tuple[float, float]:
        """Grids of candidate steps (one batched prediction each) within the bound and the
        command's direction: the crossing of `desired` nearest to `best_u`, narrowed
        `BRACKET_ROUNDS` times; without any crossing, the closest prediction. Returns the
        step and its prediction."""
        cmd = ctx.cmd_delta_mu
        sign = math.copysign(1.0, cmd)
        lo = max(abs(cmd) - self.max_correction_mm, 0.0)
        hi = abs(cmd) + self.max_correction_mm
        a, b = lo, hi
        for _ in range(BRACKET_ROUNDS):
            grid = sign * np.linspace(a, b, BRACKET_N)
            predicted = self.predictor.predict(ctx, grid)
            f = predicted - desired
            i_best = int(np.argmin(np.abs(f)))
            if abs(f[i_best]) < best_e:
                best_u, best_e = float(grid[i_best]), float(abs(f[i_best]))
                best_p = float(predicted[i_best])
            cross = np.flatnonzero(np.signbit(f[:-1]) != np.signbit(f[1:]))
            if cross.size == 0 or best_e < self.tol_mm:
                break
            k = int(cross[np.argmin(np.abs(grid[cross] - best_u))])
            a, b = sorted((abs(float(grid[k])), abs(float(grid[k + 1]))))
            fa, fb = float(f[k]), float(f[k + 1])
            # the interval's linear interpolation, if it beats the grid's best point
            t = fa / (fa - fb) if fa != fb else 0.5
            u_t = float(grid[k] + t * (grid[k + 1] - grid[k]))
            p_t = self.predictor.predict_one(ctx, u_t)
            if abs(p_t - desired) < best_e:
                best_u, best_p, best_e = u_t, p_t, abs(p_t - desired)
        return best_u, best_p

    def compensate(self, ctx: StepContext) -> float:
        self._made = self._solved = None
        cmd = ctx.cmd_delta_mu
        if cmd == 0.0:
            return 0.0  # a pause is never turned into a move
        desired = self.desired_mm(ctx)
        u = self.solve(ctx, desired) if self.predictor.applies(ctx, desired) else desired
        if not math.isfinite(u) or (u != 0.0 and math.copysign(1.0, u) != math.copysign(1.0, cmd)):
            u = cmd  # never reverse a commanded direction
        bound = self.max_correction_mm
        clamped = min(max(u, cmd - bound), cmd + bound)
        if clamped != u:
            self.bounded_n += 1
            log.debug("correction_bounded", cmd_mm=cmd, wanted_mm=u, sent_mm=clamped)
        if self._solved is not None and self._solved[0] == clamped:
            self._made = (ctx, clamped, self._solved[1])
        return clamped

    def prediction_of(self, ctx: StepContext, sent_mm: float) -> float | None:
        """The prediction already made for the step just sent (the solver's own candidate), if
        it was one: the watch then needs no inference of its own."""
        made = self._made
        return made[2] if made is not None and made[0] is ctx and made[1] == sent_mm else None

    def observe(self, ctx: StepContext, sent_mu: float, measured_delta_mu: float) -> None:
        self._made = None
        self.predictor.observe(ctx, sent_mu, measured_delta_mu)

    def reset(self) -> None:
        self._made = None
        self._last_solved = None
        self.predictor.reset()


def build(config: CompensationConfig, plant=None) -> PredictiveCompensator:
    """From configuration; `plant` (a PlantSpec) replaces `plant_file` for kind "model"."""
    if config.kind == "none":
        predictor: Predictor = IdentityPredictor()
        rule = "paper"
    elif config.kind == "model":
        from firmware_shims.world.plant import load_plant

        if plant is None:
            assert config.plant_file is not None  # the config validator requires it for "model"
            try:
                plant = load_plant(config.plant_file)
            except Exception as exc:  # a bad file is a start-up error naming it
                raise ValueError(f"compensation plant file {config.plant_file}: {exc}") from exc
        predictor = PhysicsPredictor(plant)
        rule = "inverse"
    else:
        from slave_daemon.compensation.onnx import DEFAULT_MODEL

        predictor = learned_predictor(config.model_file or DEFAULT_MODEL)
        rule = config.kind
    comp = PredictiveCompensator(
        predictor,
        rule=rule,
        feedback=config.feedback,
        max_correction_mm=config.max_correction_mm,
        iterations_n=config.iterations_n,
    )
    log.info(
        "compensator",
        kind=config.kind,
        feedback=config.feedback,
        model_id=comp.model_id,
        max_correction_mm=config.max_correction_mm,
    )
    return comp

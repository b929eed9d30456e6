"""The plant + learned residual's training recipe: smaller batches and a learning rate decayed
to a tenth (tools/calibrate/train.py `RESIDUAL`), a schedule the other models do not get."""

from __future__ import annotations

import itertools

import pytest

from tools.calibrate.train import CANDIDATE, RESIDUAL
from tools.training.models import PAPER_CONFIGS, ModelConfig

pytestmark = pytest.mark.timeout(60)


def test_the_residual_decays_its_learning_rate_to_a_tenth_over_its_batches() -> None:
    import torch

    from tools.training.fit import _schedule

    config = PAPER_CONFIGS["gru"].model_copy(update={**CANDIDATE, **RESIDUAL})
    assert config.batch_n < CANDIDATE["batch_n"] and config.lr_final_ratio == pytest.approx(0.1)
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=config.lr)
    sched = _schedule(opt, config, 40)
    assert sched is not None
    lrs = []
    for _ in range(40):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(config.lr)
    assert lrs[20] == pytest.approx(config.lr * 0.55)  # half-way down the cosine
    assert all(a > b for a, b in itertools.pairwise(lrs))
    assert opt.param_groups[0]["lr"] == pytest.approx(config.lr * 0.1)


def test_a_config_without_a_schedule_keeps_a_constant_rate_and_its_old_dump() -> None:
    """The shipped model's configuration (and so its artefact's metadata and model id) is what
    it was before the schedule existed."""
    import torch

    from tools.training.fit import _schedule

    config = PAPER_CONFIGS["gru"].model_copy(update=CANDIDATE)
    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=config.lr)
    assert _schedule(opt, config, 40) is None
    assert "lr_final_ratio" not in config.model_dump()
    with_schedule = config.model_copy(update=RESIDUAL)
    dumped = with_schedule.model_dump(mode="json")
    assert dumped["lr_final_ratio"] == pytest.approx(0.1)
    assert ModelConfig.model_validate(dumped) == with_schedule

"""The profile registry: every named profile sets every stage, and every command reads its budget from it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from scvla.baselines.train_lerobot import TrainLeRobotConfig
from scvla.checks import did_you_mean
from scvla.models.dit import DIT_PRESETS, DiTConfig
from scvla.pipeline.reproduce import ReproduceConfig, build_plan
from scvla.profiles import PROFILES, BaseBudget, LeRobotBudget, ReproduceSettings, ResidualBudget, get_profile
from scvla.rl.config import TABLE8, sac_config_for
from scvla.train.base import TrainBaseConfig
from scvla.train.residual import TrainResidualConfig

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("name", list(PROFILES))
def test_every_profile_sets_every_stage(name):
    p = get_profile(name)
    assert p.name == name and p.dit_preset in DIT_PRESETS
    assert isinstance(p.base, BaseBudget) and isinstance(p.residual, ResidualBudget)
    assert isinstance(p.lerobot, LeRobotBudget) and isinstance(p.reproduce, ReproduceSettings)
    for stage in (p.base, p.residual, p.lerobot, p.reproduce):
        for f in dataclasses.fields(stage):
            v = getattr(stage, f.name)
            assert not isinstance(v, int) or v > 0, (name, f.name)  # no zero step count, period or batch
    assert p.reproduce.seeds and set(p.reproduce.oar_base_seeds) <= set(p.reproduce.seeds)
    for task in TABLE8:  # a Stage II run for every paper task, within Table 8's own length
        assert 0 < p.residual.steps_for(task, TABLE8[task][0]) <= TABLE8[task][0]


def test_the_paper_profile_is_the_papers_model_and_step_counts():
    p = get_profile("paper")
    assert DiTConfig.preset(p.dit_preset) == DIT_PRESETS["paper"]
    assert (DIT_PRESETS["paper"].width, DIT_PRESETS["paper"].depth) == (1536, 16)  # GR00T N1.5's action head
    assert p.base.steps == 50_000 and p.lerobot.steps == 200_000
    for task, (total, starts, explore, *_) in TABLE8.items():
        sac = sac_config_for(task, "paper")
        run = sac.schedule
        assert (run.total_steps, run.learning_starts, run.exploration_steps, sac.algo.batch_size) == (total, starts,
                                                                                                      explore, 1024)


def test_each_command_reads_its_budget_from_the_registry(tmp_path):
    for name, p in PROFILES.items():
        assert TrainBaseConfig(budget=name, out=tmp_path / "b").resolved() == dataclasses.asdict(p.base)
        for policy in ("diffusion", "act"):
            lerobot = TrainLeRobotConfig(budget=name, policy=policy, out=tmp_path / "l")
            assert lerobot.total_steps() == p.lerobot.steps_for(policy)
        res = TrainResidualConfig(base=Path("x"), task="StackCube-v1", budget=name, out=tmp_path / "r")
        assert res.cadence()[:2] == (p.residual.eval_every, p.residual.eval_episodes)
        assert res.sac_config().schedule.total_steps == p.residual.steps_for("StackCube-v1", TABLE8["StackCube-v1"][0])
    assert [PROFILES["cpu"].lerobot.steps_for(x) for x in ("diffusion", "act")] == [3_000, 2_000]  # equal compute
    demos = [s for s in build_plan(ReproduceConfig(profile="cpu")) if s.argv[0] == "demos"]
    assert {s.argv[s.argv.index("--num") + 1] for s in demos} == {str(PROFILES["cpu"].reproduce.demos)}


def test_one_did_you_mean():
    assert did_you_mean("cpuu", PROFILES) == " Did you mean 'cpu'?"
    assert did_you_mean("zzz", PROFILES) == ""
    with pytest.raises(KeyError, match="unknown budget 'papr'.* Did you mean 'paper'"):
        get_profile("papr")

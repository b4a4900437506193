"""Stage I training helpers that need no simulator: state-noise augmentation and resume identity."""

import json

import pytest
import torch

from scvla.checkpoint import dataclass_dict
from scvla.data import keys
from scvla.errors import ScvlaError
from scvla.profiles import PROFILES
from scvla.train.base import TrainBaseConfig, _comparable, augment_states

pytestmark = pytest.mark.unit


def _batch():
    g = torch.Generator().manual_seed(0)
    return {keys.STATE: torch.randn(8, 10, generator=g), keys.PROPRIO: torch.randn(8, 8, generator=g),
            keys.ACTION: torch.randn(8, 16, 7, generator=g), keys.DELTA_STATE: torch.randn(8, 7, generator=g)}


def test_state_noise_perturbs_the_inputs_only_and_is_free_when_off():
    batch, gen = _batch(), torch.Generator().manual_seed(1)
    before = gen.get_state()
    assert augment_states(batch, 0.0, gen) is batch and torch.equal(gen.get_state(), before)  # no draw at 0
    noisy = augment_states(batch, 0.1, gen)
    for k in (keys.STATE, keys.PROPRIO):
        d = noisy[k] - batch[k]
        assert 0.05 < float(d.std()) < 0.2 and float(d.abs().min()) > 0
    for k in (keys.ACTION, keys.DELTA_STATE):  # targets untouched
        assert noisy[k] is batch[k]
    with pytest.raises(ScvlaError, match="--state-noise"):
        TrainBaseConfig(state_noise=-0.1)


def test_a_run_recorded_before_an_option_existed_resumes_as_the_same_config():
    def record(**kw):
        return dict(cfg=json.loads(json.dumps(dataclass_dict(TrainBaseConfig(**kw)), default=str)), budget={},
                    tasks=["PlaceSphere-v1"])

    now = record()
    older = dict(now, cfg={k: v for k, v in now["cfg"].items() if k != "state_noise"})
    older["cfg"]["data"] = {k: v for k, v in now["cfg"]["data"].items() if k != "ds_jitter"}  # nested, too
    assert _comparable(older) == _comparable(now)
    assert _comparable(older) != _comparable(record(state_noise=0.05))
    assert _comparable(record(num_threads=2)) == _comparable(now)  # switches that change nothing


def test_the_budget_names_the_state_noise_and_a_run_folder_names_a_recipe_beyond_the_papers():
    cpu = PROFILES["cpu"].base.state_noise
    assert PROFILES["paper"].base.state_noise == 0.0  # the paper's recipe has none
    assert TrainBaseConfig(task="StackCube-v1", budget="cpu").resolved()["state_noise"] == cpu
    assert TrainBaseConfig(task="StackCube-v1", budget="cpu", state_noise=0.0).resolved()["state_noise"] == 0.0
    plain = TrainBaseConfig(task="StackCube-v1", budget="cpu", seed=43, state_noise=0.0).run_dir()
    assert str(plain) == "runs/base/StackCube-v1__full__s43"
    noisy = TrainBaseConfig(task="StackCube-v1", budget="cpu", seed=43, state_noise=0.25).run_dir()
    assert str(noisy) == "runs/base/StackCube-v1__full__s43__noise0.25"  # never resumed as the plain run


def test_a_flag_and_a_budget_default_of_the_same_noise_are_the_same_run():
    def record(budget_noise=None, **kw):
        cfg = TrainBaseConfig(**kw)
        budget = dict(steps=12000) if budget_noise is None else dict(steps=12000, state_noise=budget_noise)
        return dict(cfg=json.loads(json.dumps(dataclass_dict(cfg), default=str)), budget=budget, tasks=["x"])

    flagged_before = record(state_noise=0.1)  # made before the budget named it: the flag, budget silent
    default_now = record(budget_noise=0.1)  # today: flag unset, the budget's 0.1
    assert _comparable(flagged_before) == _comparable(default_now)
    assert _comparable(record(budget_noise=0.0)) == _comparable(record(state_noise=0.0))
    assert _comparable(record(budget_noise=0.1)) != _comparable(record(state_noise=0.0))

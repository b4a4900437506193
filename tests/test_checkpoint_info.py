"""`describe(folder)`: every kind of checkpoint read once into a typed description; anything wrong is one line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from scvla.checkpoint import META, save_checkpoint
from scvla.runfolder.checkpoint_info import LEGACY_DS_HORIZON, RESIDUAL, SPI_BASE, describe
from scvla.data.normalize import Normalizer
from scvla.data.normalize import Stats
from scvla.errors import ScvlaError
from scvla.eval.rollout import checkpoint_record
from scvla.policies.loading import load_model
from scvla.models.dit import DIT_PRESETS
from scvla.models.policy_config import PolicyConfig
from scvla.policies.spi import SPIPolicyModel

pytestmark = pytest.mark.unit

TASK = "PlaceSphere-v1"


def _normalizer() -> Normalizer:
    one = lambda d: Stats(np.zeros(d), np.ones(d), 1)  # noqa: E731
    return Normalizer([TASK], {TASK: one(12)}, 12, one(7), one(8), one(7))


def _spi_meta(**extra) -> dict:
    policy = PolicyConfig(dit_preset="tiny")
    return dict(kind=SPI_BASE, policy=dict(dit_preset="tiny", ablation=policy.ablation, obs_encoders=["state"]),
                normalizer=_normalizer().to_dict(), instructions=["place the sphere"], tasks=[TASK], obs_mode="state",
                train_config=dict(cfg=dict(seed=43, budget="tiny", data=dict(ds_horizon=7)), budget=dict(batch_size=8)),
                code=dict(scvla="0.1.0", commit="abc", dirty=False), weights="ema", step=40, train_seconds=12.5,
                demos=[dict(task=TASK, episodes=4, demo_hash="sha256:feed")]) | extra


@pytest.fixture
def spi_ckpt(tmp_path) -> Path:
    """A real (tiny) SPI base checkpoint, written as train-base writes one."""
    model = SPIPolicyModel(PolicyConfig(dit_preset="tiny"), _normalizer(), ["place the sphere"])
    return save_checkpoint(tmp_path / "base" / "checkpoint", model, _spi_meta())


def _edit(folder: Path, edit) -> Path:
    path = folder / META
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    return folder


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


def test_spi_base_is_described_and_loads(spi_ckpt):
    info = describe(spi_ckpt)
    assert (info.kind, info.tasks, info.obs_mode, info.execute, info.ds_horizon) == (SPI_BASE, [TASK], "state", None, 7)
    t = info.trained
    assert (t.seed, t.demo_hash, t.budget, t.step, t.code["commit"]) == (43, "sha256:feed", "tiny", 40, "abc")
    assert t.seconds == 12.5  # the compute a result row states
    assert info.spi.policy == PolicyConfig(dit_preset="tiny") and info.spi.weights == "ema"
    assert info.spi.batch_size == 8 and info.spi.instructions == ["place the sphere"]
    record = checkpoint_record(info)  # what an evaluation result states about the training: its compute too
    assert (record["steps"], record["batch_size"], record["train_seconds"]) == (40, 8, 12.5)
    tiny = DIT_PRESETS["tiny"]  # and the model it trained, so a row of another size or regularisation is its own
    assert record["model"] == dict(width=tiny.width, depth=tiny.depth, dropout=tiny.dropout)
    assert record["weight_decay"] is None  # this train config does not name it
    assert info.spi.normalizer.to_dict() == _normalizer().to_dict()
    model, same = load_model(spi_ckpt)
    assert model.cfg == info.spi.policy and same.trained == info.trained


def test_old_checkpoints_get_the_defaults_they_were_read_with(spi_ckpt):
    """Entries early checkpoints lack: ds_horizon 5, raw weights, no demo hash, no seed."""
    _edit(spi_ckpt, lambda m: {k: v for k, v in m.items() if k not in ("weights", "demos", "train_config")})
    info = describe(spi_ckpt)
    assert info.ds_horizon == LEGACY_DS_HORIZON == 5 and info.spi.weights == "raw"
    assert (info.trained.seed, info.trained.demo_hash, info.trained.budget, info.spi.batch_size) == (None,) * 4


def test_the_state_noise_a_base_trained_with_is_read_from_its_budget_or_its_flag(spi_ckpt):
    """Since the budget names the noise (`BaseBudget.state_noise`) it is read there; a run made before that trained
    with its own `--state-noise` flag, and one made before the flag existed with none."""
    assert describe(spi_ckpt).spi.state_noise == 0.0  # nothing recorded: no noise
    def with_train_config(**tc):
        return lambda m: dict(m, train_config=dict(m["train_config"], **tc))
    _edit(spi_ckpt, with_train_config(cfg=dict(seed=43, budget="tiny", state_noise=0.05)))
    assert describe(spi_ckpt).spi.state_noise == 0.05
    _edit(spi_ckpt, with_train_config(cfg=dict(seed=43, budget="tiny", state_noise=None),
                                      budget=dict(batch_size=8, state_noise=0.1)))
    assert describe(spi_ckpt).spi.state_noise == 0.1


def test_residual_and_lerobot_checkpoints(tmp_path, spi_ckpt):
    res = tmp_path / "res"
    res.mkdir()
    sac = dict(hidden_dims=[32, 32], log_std_min=-5.0, log_std_max=2.0, residual_scale_eval=0.005, action_low=-1.0,
               action_high=1.0)
    (res / META).write_text(json.dumps(dict(
        kind=RESIDUAL, task=TASK, tasks=[TASK], sac=sac, base_checkpoint=str(spi_ckpt), execute=5, obs_mode="state",
        train_config=dict(cfg=dict(seed=3, budget="cpu", use_guidance=False, r_env="sparse")), step=320,
        checkpoint_format=1)))
    info = describe(res)
    assert (info.kind, info.execute, info.ds_horizon, info.trained.seed, info.trained.step) == (RESIDUAL, 5, 5, 3, 320)
    assert info.residual.variant == "no_guidance+sparse" and info.residual.base_checkpoint == spi_ckpt
    # lambda to run at (`scvla eval` and `scvla serve` --residual-scale): given, else the evaluation scale
    assert (info.residual.scale(), info.residual.scale(0.0), info.residual.scale(0.02)) == (0.005, 0.0, 0.02)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ScvlaError, match="--residual-scale .*: must be a finite number >= 0"):
            info.residual.scale(bad)
    lr = tmp_path / "lr"
    lr.mkdir()
    (lr / META).write_text(json.dumps(dict(kind="lerobot", policy_type="act", n_action_steps=20, tasks=[TASK],
                                           budget="cpu", step=1500, seconds_last_session=99.0,
                                           checkpoint_format=1)))
    info = describe(lr)
    assert (info.execute, info.obs_mode, info.trained.seed, info.lerobot.policy_type) == (20, "state", 42, "act")
    assert info.trained.seconds == 99.0
    # train-lerobot records its seed in train_config.cfg (not at the top level): read from there
    meta = json.loads((lr / META).read_text())
    (lr / META).write_text(json.dumps(dict(meta, train_config=dict(cfg=dict(seed=7, policy="act")))))
    assert describe(lr).trained.seed == 7


@pytest.mark.parametrize("edit, expect", [
    (lambda m: {k: v for k, v in m.items() if k != "normalizer"}, "has no 'normalizer' entry"),
    (lambda m: {k: v for k, v in m.items() if k != "tasks"}, "has no 'tasks' entry"),
    (lambda m: dict(m, obs_mode=3), "'obs_mode' is a int, not a str"),
    (lambda m: dict(m, normalizer={"tasks": [TASK]}), "'normalizer' is incomplete or malformed"),
    # another architecture's config (a ResNet policy, say): not a size-mismatch traceback later
    (lambda m: dict(m, policy=dict(backbone="resnet18", layers=50)), "'policy' does not describe an SPI policy"),
    (lambda m: dict(m, policy=dict(m["policy"], dit_preset="huge")), "'policy' does not describe an SPI policy"),
])
def test_a_broken_spi_checkpoint_is_one_line(spi_ckpt, edit, expect):
    _edit(spi_ckpt, edit)
    with pytest.raises(ScvlaError, match=expect) as e:
        describe(spi_ckpt)
    assert str(spi_ckpt) in _one_line(e)


def test_another_architecture_with_the_same_keys_fails_on_the_weights(spi_ckpt):
    _edit(spi_ckpt, lambda m: dict(m, policy=dict(m["policy"], width=64)))
    describe(spi_ckpt)  # a valid description of a model these weights are not ...
    with pytest.raises(ScvlaError, match="mis-shaped") as e:
        load_model(spi_ckpt)  # ... caught by name and shape before loading
    _one_line(e)


def test_wrong_kind_is_one_line(spi_ckpt, tmp_path):
    with pytest.raises(ScvlaError, match=r"is a 'spi_base' checkpoint \(an SPI base policy\), not a residual") as e:
        describe(spi_ckpt, (RESIDUAL,))
    _one_line(e)
    _edit(spi_ckpt, lambda m: dict(m, kind="weird"))
    with pytest.raises(ScvlaError, match="is a 'weird' checkpoint, not an SPI base policy") as e:
        describe(spi_ckpt)
    _one_line(e)
    with pytest.raises(ScvlaError, match="no checkpoint at"):
        describe(tmp_path / "nothing")
    res = tmp_path / "res"
    res.mkdir()
    (res / META).write_text(json.dumps(dict(kind=RESIDUAL, task=TASK, tasks=[TASK], sac=dict(hidden_dims=[8]),
                                            base_checkpoint="x", execute=5, obs_mode="state", checkpoint_format=1)))
    with pytest.raises(ScvlaError, match="'sac' is incomplete or malformed \\(no 'log_std_min'\\)"):
        describe(res)

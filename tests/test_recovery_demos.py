"""Recovery demos (`scvla demos --recover-from`, `scvla.train.recovery`): on real ManiSkill, a tiny SPI base's
rollout is handed to the motion planner, and the set is the base set's demos followed by the planner's recoveries."""

import json

import numpy as np
import pytest

from scvla.data.demos import DemoConfig, make_demos
from scvla.data.format import load_dataset_episodes
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.errors import ScvlaError
from scvla.models.policy_config import PolicyConfig
from scvla.runfolder.checkpoint_info import describe
from scvla.train.base import TrainBaseConfig, train_base
from scvla.train.recovery import make_recovery_demos

pytestmark = pytest.mark.sim


def _cfg(tiny_base, base, out, **kw) -> DemoConfig:
    return DemoConfig(**dict(task="PlaceSphere-v1", num=1, out=out, seed_start=2, workers=1, recover_from=tiny_base,
                             recover_base=base, recover_max_steps=5, max_attempts=8, progress=False) | kw)


def test_a_recovery_set_is_the_base_set_then_plans_from_where_the_policy_handed_over(
        tiny_base, place_sphere_demos, tmp_path):
    out = tmp_path / "rec" / "PlaceSphere-v1"
    folder = make_recovery_demos(_cfg(tiny_base, place_sphere_demos, out))
    manifest, episodes = load_dataset_episodes(folder)
    base_manifest, base = load_dataset_episodes(place_sphere_demos)
    assert [e["source"] for e in manifest["episodes"]] == ["base"] * len(base) + ["recovery"]
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(episodes, base))  # the base demos, as they are
    assert manifest["demo_hash"] != base_manifest["demo_hash"]
    rec = manifest["recovery"]
    assert rec["base_demo_hash"] == base_manifest["demo_hash"] and rec["recovery_episodes"] == 1
    assert rec["checkpoint_weights"].startswith("sha256:")
    assert rec["handovers"] == {"step limit": manifest["stats"]["attempts"]}  # every rollout ran its 5 steps
    assert manifest["stats"]["planner_success_rate"] == 1 / manifest["stats"]["attempts"]  # one plan kept, num=1
    attempts = [json.loads(x) for x in (out / "attempts.jsonl").read_text().splitlines()]
    kept = [a for a in attempts if a["replayed"]]
    assert len(kept) == 1 and kept[0]["seed"] == episodes[-1].seed >= 2
    assert all(a["handover"] == "step limit" and a["policy_steps"] == 5 for a in attempts)  # --recover-max-steps 5
    # The demo starts where the policy left the arm after 5 steps, not at the seed's initial state.
    env = ScvlaEnv(EnvConfig(task="PlaceSphere-v1", obs_mode="state"))
    first = env.reset(seed=episodes[-1].seed)[0]["tcp_pose"]
    assert np.linalg.norm(episodes[-1].tcp_pose[0][:3] - first[:3]) > 1e-4
    assert episodes[-1].success[-1]
    # Re-running the same command finishes at once, to the same set.
    lines = (out / "attempts.jsonl").read_text()
    again = load_dataset_episodes(make_recovery_demos(_cfg(tiny_base, place_sphere_demos, out)))[0]
    assert again["demo_hash"] == manifest["demo_hash"] and (out / "attempts.jsonl").read_text() == lines
    # Made again from nothing, in another folder, it is the same set: a pure function of its settings.
    remade = load_dataset_episodes(make_recovery_demos(_cfg(tiny_base, place_sphere_demos, tmp_path / "again" /
                                                            "PlaceSphere-v1")))[0]
    assert remade["demo_hash"] == manifest["demo_hash"]
    # A base trained on the set records how many of its demos are recovery demos (the report labels its rows so).
    trained = describe(train_base(TrainBaseConfig(task="PlaceSphere-v1", data_root=out.parent, out=tmp_path / "b",
                                                  budget="tiny", steps=2, progress=False,
                                                  policy=PolicyConfig(dit_preset="tiny", state_tokens=2)))).trained
    assert (trained.demos, trained.recovery_demos, trained.demo_hash) == (len(base) + 1, 1, manifest["demo_hash"])
    assert describe(tiny_base).trained.recovery_demos is None


def test_recovery_inputs_that_cannot_work_are_one_clear_error(tiny_base, place_sphere_demos, demo_root, tmp_path):
    with pytest.raises(ScvlaError, match="go together"):
        DemoConfig(task="PlaceSphere-v1", recover_from=tiny_base)
    with pytest.raises(ScvlaError, match="past them"):
        make_recovery_demos(_cfg(tiny_base, place_sphere_demos, tmp_path / "a", seed_start=1))
    with pytest.raises(ScvlaError, match="holds StackCube-v1 demonstrations"):
        make_recovery_demos(_cfg(tiny_base, demo_root / "StackCube-v1", tmp_path / "b"))
    with pytest.raises(ScvlaError, match="no such checkpoint"):
        make_recovery_demos(_cfg(tmp_path / "nothing", place_sphere_demos, tmp_path / "c"))
    with pytest.raises(ScvlaError, match="make_recovery_demos"):  # the plain driver cannot roll a policy out
        make_demos(_cfg(tiny_base, place_sphere_demos, tmp_path / "d"))


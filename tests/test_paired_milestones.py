"""Milestones paired episode by episode (`scvla.eval.compare.paired_milestones`, McNemar) and
scripts/paired_milestones.py, which reads the result files: on constructed results."""

import importlib.util
import json
from pathlib import Path

import pytest

from scvla.eval.compare import mcnemar_exact, paired_milestones

pytestmark = pytest.mark.unit

_spec = importlib.util.spec_from_file_location("paired_milestones",
                                               Path(__file__).parents[1] / "scripts" / "paired_milestones.py")
pm = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pm)


def _result(path: Path, grasped: list[int], success: list[int]) -> Path:
    episodes = [dict(seed=1_000_000 + i, success=bool(s), length=100, milestones=dict(grasped=bool(g)))
                for i, (g, s) in enumerate(zip(grasped, success))]
    path.write_text(json.dumps(dict(kind="eval", episodes=episodes)))
    return path


def test_mcnemar_exact_values():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 5) == pytest.approx(2 / 32)  # all 5 discordant pairs one way
    assert mcnemar_exact(3, 3) == 1.0


def test_pairing_is_by_evaluation_seed_and_counts_only_milestones_both_recorded():
    a = dict(episodes=[dict(seed=1, success=True, milestones=dict(grasped=True)), dict(seed=2, success=False),
                       dict(seed=9, success=True)])
    b = dict(episodes=[dict(seed=2, success=True, milestones=dict(grasped=True)),
                       dict(seed=1, success=False, milestones=dict(grasped=False))])
    res = paired_milestones([(a, b)])  # seed 9 has no partner; seed 2's A record names no milestone
    assert res["success"] == dict(a=0.5, b=0.5, lost=1, won=1, pairs=2, p_value=1.0)
    assert res["grasped"]["pairs"] == 1 and res["grasped"]["won"] == 1 and res["grasped"]["a"] == 1.0


def test_pairs_by_seed_and_counts_what_was_lost(tmp_path):
    # Seed 0: both grasp; seeds 1-3: B grasps, A does not; seed 4: A grasps, B does not. Success is unchanged.
    a = _result(tmp_path / "a.json", grasped=[1, 0, 0, 0, 1], success=[1, 0, 0, 0, 0])
    b = _result(tmp_path / "b.json", grasped=[1, 1, 1, 1, 0], success=[1, 0, 0, 0, 0])
    res = pm.paired([a], [b])
    assert res["grasped"]["lost"] == 3 and res["grasped"]["won"] == 1 and res["grasped"]["pairs"] == 5
    assert res["grasped"]["a"] == pytest.approx(0.4) and res["grasped"]["b"] == pytest.approx(0.8)
    assert res["success"]["lost"] == 0 and res["success"]["won"] == 0 and res["success"]["p_value"] == 1.0


def test_unequal_file_lists_are_a_clear_error(tmp_path):
    a = _result(tmp_path / "a.json", [1], [1])
    with pytest.raises(SystemExit, match="same number of files"):
        pm.main(["--a", str(a), str(a), "--b", str(a)])

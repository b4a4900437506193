"""scripts/paired_milestones.py: milestones paired episode by episode, on constructed result files."""

import importlib.util
import json
from pathlib import Path

import pytest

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
    assert pm.mcnemar_exact(0, 0) == 1.0
    assert pm.mcnemar_exact(0, 5) == pytest.approx(2 / 32)  # all 5 discordant pairs one way
    assert pm.mcnemar_exact(3, 3) == 1.0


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

"""scripts/paired_rows.py: two rows' result files paired by (training seed, evaluation seed): on constructed results."""

import importlib.util
import json
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

_spec = importlib.util.spec_from_file_location("paired_rows", Path(__file__).parents[1] / "scripts" / "paired_rows.py")
pr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pr)


def _row(folder: Path, seed: int, success: list[int]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    episodes = [dict(seed=1_000_000 + i, success=bool(s), length=100) for i, s in enumerate(success)]
    (folder / f"T__full__s{seed}.json").write_text(json.dumps(dict(kind="eval", policy=dict(kind="spi", train_seed=seed),
                                                                   episodes=episodes)))


def test_pairs_by_training_seed_and_episode_and_writes_the_comparison(tmp_path, capsys):
    for seed in (42, 43):
        _row(tmp_path / "a", seed, [1] * 20)
        _row(tmp_path / "b", seed, [1] * 10 + [0] * 10)
    _row(tmp_path / "b", 44, [0] * 20)  # a seed A lacks pairs with nothing
    out = tmp_path / "c.json"
    pr.main([str(tmp_path / "a" / "*.json"), str(tmp_path / "b" / "*.json"), "--json", str(out)])
    c = json.loads(out.read_text())["comparison"]
    assert (c["diff"], c["seeds"], c["pairs"]) == (0.5, 2, 40) and c["ci95"][0] > 0 and c["verdict"] == "reproduced"
    assert "A - B = +0.500" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no result file matches"):
        pr.main([str(tmp_path / "none" / "*.json"), str(tmp_path / "b" / "*.json")])

"""`scvla open-loop` on a real trained base and real demos: its record, its determinism, and a foreign demo set refused."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from scvla.cli import main
from scvla.data.format import load_dataset_episodes

pytestmark = pytest.mark.sim


def test_open_loop_replays_the_bases_own_demos_and_refuses_another_set(tiny_base, place_sphere_demos, tmp_path,
                                                                       capsys):
    argv = ["open-loop", "--checkpoint", str(tiny_base), "--task", "PlaceSphere-v1", "--demos",
            str(place_sphere_demos), "--episodes", "2", "--seed", "3"]
    assert main(argv + ["--out", str(tmp_path / "a.json")]) == 0
    res = json.loads((tmp_path / "a.json").read_text())
    assert (tmp_path / "a.png").stat().st_size > 0
    _, episodes = load_dataset_episodes(place_sphere_demos, load_rgb=False)
    assert [r["seed"] for r in res["episodes"]] == [ep.seed for ep in episodes[:2]]
    for rec, ep in zip(res["episodes"], episodes):
        closes = np.flatnonzero(ep.actions[:, 6] < res["gripper_closed_below"])
        assert rec["close_demo"]["step"] == int(closes[0])  # the demos' own grasp, read off their actions
        assert len(rec["error"]) == 7 and all(np.isfinite(rec["error"])) and 0 <= rec["gripper_agreement"] <= 1
    assert res["policy"]["demo_hash"] == res["demos"]["demo_hash"]
    assert main(argv + ["--out", str(tmp_path / "b.json")]) == 0  # the noise is seeded per demo: the same numbers
    assert json.loads((tmp_path / "b.json").read_text())["episodes"] == res["episodes"]

    other = tmp_path / "other"  # the same frames under another set's hash: not what the base was trained on
    shutil.copytree(place_sphere_demos, other)
    manifest = json.loads((other / "manifest.json").read_text())
    (other / "manifest.json").write_text(json.dumps(manifest | {"demo_hash": "sha256:0000000000000000"}))
    capsys.readouterr()
    assert main(argv[:6] + [str(other)] + argv[7:] + ["--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "was trained on" in err and "--demos" in err and not (tmp_path / "c.json").exists()

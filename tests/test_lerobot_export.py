"""`scvla export-lerobot` round-trips through LeRobot itself (its writer, then LeRobotDataset to load back).

Needs the isolated LeRobot venv (`make lerobot-env`, ~8 GB): `make test-baselines` sets it up and runs
these tests; plain `make test` skips them when that venv is absent (and says so)."""

import numpy as np
import pytest

from scvla.baselines.export import ExportLeRobotConfig, export_lerobot
from scvla.baselines.lerobot_env import lerobot_python, run_side
from scvla.cli import main
from tests.conftest import needs_lerobot
from scvla.data.format import load_dataset_episodes
from scvla.errors import ScvlaError

pytestmark = pytest.mark.e2e



@needs_lerobot
def test_export_round_trips_through_lerobot(place_sphere_demos, tmp_path):
    out = export_lerobot(ExportLeRobotConfig(data=(place_sphere_demos,), out=tmp_path / "ps"))
    res = run_side("dataset_io.py", "read", out, "scvla/PlaceSphere-v1", tmp_path / "back.npz")
    _, episodes = load_dataset_episodes(place_sphere_demos, load_rgb=False)
    assert res == {"episodes": len(episodes), "frames": sum(ep.length for ep in episodes), "fps": 20}
    back = np.load(tmp_path / "back.npz")
    for i, ep in enumerate(episodes):
        np.testing.assert_array_equal(back[f"action_{i}"], ep.actions.astype(np.float32))
        np.testing.assert_array_equal(back[f"state_{i}"], ep.state[: ep.length].astype(np.float32))
        np.testing.assert_array_equal(back[f"frame_index_{i}"], np.arange(ep.length))
        assert str(back["tasks"][i]) == ep.instruction
    with pytest.raises(ScvlaError, match="already exists"):
        export_lerobot(ExportLeRobotConfig(data=(place_sphere_demos,), out=out))
    assert not (tmp_path / ".ps.partial").exists()


@needs_lerobot
def test_lerobot_train_reads_the_same_samples_from_memory(place_sphere_demos, tmp_path):
    # `scvla train-lerobot` runs lerobot-train with its dataset queries answered from memory: every tensor of DP's
    # samples (2-frame history, 16-step chunk, padding flags) must equal LeRobot's own, on all episodes and on a
    # subset (where LeRobot maps absolute to relative indices)
    out = export_lerobot(ExportLeRobotConfig(data=(place_sphere_demos,), out=tmp_path / "ps"))
    res = run_side("train.py", "check", out, "scvla/PlaceSphere-v1")
    assert res["equal"] is True and res["samples"] == 128


def test_export_bad_input_is_one_line(tmp_path, capsys, monkeypatch):
    assert main(["export-lerobot", "--data", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    monkeypatch.setenv("SCVLA_LEROBOT_VENV", str(tmp_path / "no-venv"))
    with pytest.raises(ScvlaError, match="make lerobot-env"):
        lerobot_python()

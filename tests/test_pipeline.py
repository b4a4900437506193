"""`scvla pipeline` end to end on real ManiSkill at a tiny size: report folder, caching, partial re-runs."""

import dataclasses
import json

import matplotlib.pyplot as plt
import pytest

from scvla.cli import main
from scvla.pipeline.main_job import PipelineConfig, run_pipeline

pytestmark = pytest.mark.e2e

TASK = "PickCube-v1"  # a fifth task, outside the paper: its demos are planned here, its residual scales derived


def test_pipeline_writes_the_report_folder_and_reruns_only_what_changed(tmp_path):
    """The main job end to end, at a tiny size: demos -> SPI -> eval -> OAR -> eval -> video -> report, on a task
    the paper does not have (so nothing in the path is specific to the paper's four)."""
    # 64 steps of SAC updates (after the cpu budget's batch of 256), one episode per in-training evaluation and a
    # 96-pixel video: the stages are the main job's, at a tiny size
    cfg = PipelineConfig(task=TASK, out=tmp_path, demos=2, demo_workers=1, base_steps=20, base_threads=1,
                         rl_steps=320, rl_learning_starts=256, rl_exploration_steps=64, eval_episodes=2,
                         rl_eval_episodes=1, max_episode_steps=30, video_size=96)
    report = run_pipeline(cfg)
    rep = cfg.out / "report"
    text = report.read_text()
    assert report == rep / "report.md"
    assert f"Made by `scvla pipeline --task {TASK} --out {cfg.out} --demos 2 --demo-workers 1 --base-steps 20" in text
    assert "| SC-VLA (SPI), Stage I |" in text and "| SC-VLA (SPI, OAR), Stage I + II |" in text
    res = json.loads((rep / "results.json").read_text())
    assert res["base"]["summary"]["episodes"] == 2 and res["residual"]["summary"]["episodes"] == 2
    assert res["residual"]["policy"]["kind"] == "residual" and res["base"]["policy"]["kind"] == "spi"
    assert res["base"]["policy"]["train_seconds"] > 0  # each row states the compute that trained it
    # ... and the number of demos per task, which keeps rows on other data apart (`scvla.eval.rows.demos_note`)
    assert res["base"]["policy"]["demos"] == 2 and res["residual"]["policy"]["base_demos"] == 2
    assert res["residual"]["policy"]["curves"]["train"]["rows"]  # learning curves travel with the result
    for png in ("oar_train_curve.png", "oar_eval_curve.png"):
        assert (rep / png).read_bytes()[:4] == b"\x89PNG"
    media = [p for p in ("rollout.mp4", "rollout.png") if (rep / p).exists()]
    assert media and (rep / media[0]).stat().st_size > 1000
    state = json.loads((cfg.out / "stages.json").read_text())
    assert list(state) == ["demos", "train-base", "eval-base", "train-residual", "eval-residual", "video"]
    assert "--eval-episodes 1 " in state["train-residual"]["command"] and "--video-size 96" in state["video"]["command"]
    assert plt.imread(rep / "rollout_still.png").shape[:2] == (96, 96)  # the imagination overlay's still
    assert res["residual"]["task"] == TASK
    meta = json.loads((cfg.out / "residual" / "checkpoint" / "config.json").read_text())
    check = meta["residual_scale_check"]  # no Table 8 entry for this task: scales from the base's own actions
    assert check["rule"].startswith("derived") and meta["sac"]["residual_scale_train"] == pytest.approx(
        0.15 * check["base_pos_action_std"], rel=1e-2)

    # Re-running is free; changing the evaluations' episode count re-runs both evaluations and nothing else, not
    # the trainings between and after them. (One test, not two: this part changes the folder the part above reads.)
    before = json.loads((cfg.out / "stages.json").read_text())
    weights = {run: cfg.out / run / "checkpoint" / "model.safetensors" for run in ("base", "residual")}
    mtimes = {run: path.stat().st_mtime_ns for run, path in weights.items()}
    run_pipeline(cfg)
    assert json.loads((cfg.out / "stages.json").read_text()) == before  # nothing ran again
    run_pipeline(dataclasses.replace(cfg, eval_episodes=1))
    after = json.loads((cfg.out / "stages.json").read_text())
    for name in ("demos", "train-base", "train-residual", "video"):
        assert after[name] == before[name], name
    for name in ("eval-base", "eval-residual"):
        assert after[name]["key"] != before[name]["key"]
        assert json.loads((cfg.out / "eval" / f"{name.split('-')[1]}.json").read_text())["summary"]["episodes"] == 1
    assert {run: path.stat().st_mtime_ns for run, path in weights.items()} == mtimes


def test_pipeline_bad_input_is_one_line(tmp_path, capsys):
    assert main(["pipeline", "--task", "StackCub-v1", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("scvla: error: unknown task 'StackCub-v1'") and "\n" not in err
    (tmp_path / "stages.json").write_text("{oops")
    assert main(["pipeline", "--out", str(tmp_path)]) == 2
    assert "not a valid stage record" in capsys.readouterr().err

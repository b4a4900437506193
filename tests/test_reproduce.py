"""`scvla reproduce`: the plan covers the paper's tables, and earlier results made by the same command count."""

import json
import shlex
from pathlib import Path

import pytest

from scvla.errors import ScvlaError
from scvla.pipeline.reproduce import ReproduceConfig, adopt_existing, build_plan
from scvla.pipeline.stages import unmet
from scvla.policies.base import SPI_EXECUTE
from scvla.profiles import PROFILES
from scvla.runfolder.variants import DEFAULT_GUIDANCE
from scvla.train.base import base_run_tag

pytestmark = pytest.mark.unit


def test_plan_covers_tables_and_fig6():
    stages = build_plan(ReproduceConfig(profile="cpu"))
    names = [s.name for s in stages]
    assert len(names) == len(set(names))
    evals = [s for s in stages if s.argv[0] == "eval"]
    per_task = {s.name for s in evals if s.name.startswith("eval-base/") and "/all/" not in s.name}
    assert len(per_task) == 4 * 4 * 3  # four tasks x (full, no_both, no_ds, no_progress) x three training seeds
    train = next(s for s in stages if s.name == "train-base/StackCube-v1/no_ds/s44")
    assert train.argv[train.argv.index("--seed") + 1] == "44"
    assert {n.split("/")[2] for n in names if n.startswith("eval-residual/")} == {"full", "no_guidance+sparse",
                                                                                   "constant_eta"}
    oar = [n for n in names if n.startswith("eval-residual/StackCube-v1/full/")]
    assert oar == ["eval-residual/StackCube-v1/full/b42", "eval-residual/StackCube-v1/full/b43"]
    res = next(s for s in stages if s.name == "train-residual/StackCube-v1/full/b43")
    tag = base_run_tag(PROFILES["cpu"].base.state_noise)  # a recipe's state noise names the base's folder, and so
    # the residual's (none at today's cpu recipe)
    assert res.argv[res.argv.index("--base") + 1] == f"runs/base/StackCube-v1__full__s43{tag}/checkpoint"
    assert res.argv[res.argv.index("--out") + 1].startswith(f"runs/residual/StackCube-v1__full__b43{tag}__e")
    fig6 = {n.split("/")[1] for n in names if "/no_guidance+sparse/" in n or "/constant_eta/" in n}
    assert fig6 == {"PlaceSphere-v1", "PegInsertionSide-v1"}
    assert sum(1 for n in names if n.startswith("eval-base/all/")) == 8  # multi-task, evaluated per task
    tasks = ("StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1")
    baselines = [s for s in evals if s.name.startswith("eval-lerobot/")]  # DP and ACT, same harness
    assert {s.name.split("/", 1)[1] for s in baselines} == (
        {f"{t}/{p}" for t in tasks for p in ("dp", "act")} | {f"all/{p}/{t}" for t in tasks for p in ("dp", "act")})
    multi = next(s for s in stages if s.name == "train-lerobot/all/act")
    assert multi.needs == [f"demos/{t}" for t in tasks]
    train_dp = next(s for s in stages if s.name == "train-lerobot/PlaceSphere-v1/dp")
    assert train_dp.argv[:5] == ["train-lerobot", "--task", "PlaceSphere-v1", "--policy", "diffusion"]
    assert train_dp.needs == ["demos/PlaceSphere-v1"]
    for s in evals:  # 50 episodes from the default evaluation seed, never a demo / training seed
        assert s.argv[s.argv.index("--episodes") + 1] == "50" and "--seed" not in s.argv
    order = {n: i for i, n in enumerate(names)}
    assert all(order[d] < order[s.name] for s in stages for d in s.needs)
    ablation = next(s for s in stages if s.name == "train-residual/PlaceSphere-v1/no_guidance+sparse/b42")
    assert ablation.argv[-5:] == ["--total-steps", "16000", "--no-use-guidance", "--r-env", "sparse"]
    paper = build_plan(ReproduceConfig(profile="paper", only=("fig6",)))
    assert all("--total-steps" not in s.argv for s in paper) and all(
        s.argv[s.argv.index("--budget") + 1] == "paper" for s in paper if "--budget" in s.argv)
    sub = build_plan(ReproduceConfig(only=("table3",), tasks="PlaceSphere-v1"))
    assert [s.name for s in sub if s.argv[0] == "eval"] == [f"eval-base/PlaceSphere-v1/{a}/s{seed}"
                                                           for seed in (42, 43, 44) for a in ("no_ds", "no_progress")]
    with pytest.raises(ScvlaError, match="paper's tasks"):
        build_plan(ReproduceConfig(tasks="PickCube-v1"))


def test_earlier_results_of_the_same_command_are_adopted(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    stage = next(s for s in build_plan(ReproduceConfig(only=("table1",), tasks="StackCube-v1"))
                 if s.name == "eval-base/StackCube-v1/full/s42")
    out = stage.outputs[0]
    out.parent.mkdir(parents=True)
    assert not adopt_existing(stage)  # nothing there yet
    cmd = ["scvla", *stage.argv]
    cmd[cmd.index("--workers") + 1] = "2"  # workers do not change a result
    policy = {"tasks": ["StackCube-v1"], "demo_hash": "sha256:aaaa", "steps": 12_000, "budget": "cpu",
              "state_noise": PROFILES["cpu"].base.state_noise}
    out.write_text(json.dumps({"kind": "eval", "command": shlex.join(cmd), "policy": policy,
                               "config": {"execute": SPI_EXECUTE}}))
    assert not adopt_existing(stage)  # no demo set made yet: its hash is unknown
    # ... unless the plan's demos stage will install the shipped set (a fresh clone adopts the committed rows);
    # a record on another draw than the shipped one is still re-run
    from scvla.data.shipped import shipped_hash

    num = PROFILES["cpu"].reproduce.demos
    assert not adopt_existing(stage, demos=num)
    out.write_text(json.dumps({"kind": "eval", "command": shlex.join(cmd), "config": {"execute": SPI_EXECUTE},
                               "policy": dict(policy, demo_hash=shipped_hash(["StackCube-v1"]))}))
    assert adopt_existing(stage, demos=num) and not adopt_existing(stage, demos=num + 1)  # 101 demos are planned
    assert not adopt_existing(stage)
    out.write_text(json.dumps({"kind": "eval", "command": shlex.join(cmd), "policy": policy,
                               "config": {"execute": SPI_EXECUTE}}))
    manifest = tmp_path / "data/demos/StackCube-v1/manifest.json"
    manifest.parent.mkdir(parents=True)
    manifest.write_text(json.dumps({"demo_hash": "sha256:aaaa"}))
    assert adopt_existing(stage) and not unmet(stage)  # the runner adopts it only if its settings match too
    older = dict(policy, steps=6_000)  # made by the same command when `--budget cpu` meant 6k steps: re-run
    out.write_text(json.dumps({"kind": "eval", "command": shlex.join(cmd), "policy": older, "config": {"execute": SPI_EXECUTE}}))
    assert unmet(stage) == {"policy.steps": (12_000, 6_000)}
    out.write_text(json.dumps({"kind": "eval", "command": shlex.join(cmd), "policy": policy, "config": {"execute": SPI_EXECUTE}}))
    manifest.write_text(json.dumps({"demo_hash": "sha256:bbbb"}))  # trained on another draw of demos: re-run
    assert not adopt_existing(stage)
    manifest.write_text(json.dumps({"demo_hash": "sha256:aaaa"}))
    cmd[cmd.index("--episodes") + 1] = "20"  # other episodes do
    out.write_text(json.dumps({"kind": "eval", "command": shlex.join(cmd), "policy": policy}))
    assert not adopt_existing(stage)
    out.write_text("{torn")
    assert not adopt_existing(stage)
    # a demo set made here that is not the one the committed results name is said, in one line per task
    from scvla.pipeline.reproduce import demo_set_notes

    (tmp_path / "datasets/StackCube-v1").mkdir(parents=True)
    (tmp_path / "datasets/StackCube-v1/manifest.json").write_text(json.dumps({"demo_hash": "sha256:aaaa"}))
    shipped = tmp_path / "datasets"
    assert demo_set_notes(["StackCube-v1", "PlaceSphere-v1"], shipped) == []  # the same set; no PlaceSphere demos yet
    manifest.write_text(json.dumps({"demo_hash": "sha256:cccc"}))
    (note,) = demo_set_notes(["StackCube-v1"], shipped)
    assert "StackCube-v1" in note and "sha256:cccc" in note and "sha256:aaaa" in note and "re-run" in note


def test_each_stage_names_the_settings_its_record_must_show():
    """`--budget cpu` is one command whatever the profile says: every result stage says which step count (and, for
    SPI, which execution period) it stands for, so a result from an older budget is re-run, never adopted."""
    stages = {s.name: s for s in build_plan(ReproduceConfig(profile="cpu"))}
    assert stages["train-base/StackCube-v1/full/s42"].expect == {"steps": 12_000}
    noise = PROFILES["cpu"].base.state_noise
    assert stages["eval-base/StackCube-v1/full/s42"].expect == {"policy.steps": 12_000, "policy.budget": "cpu",
                                                                 "config.execute": SPI_EXECUTE,
                                                                 "policy.state_noise": noise}
    # a row recorded before evaluations named the base's state noise was trained without
    assert stages["eval-base/StackCube-v1/full/s42"].assume == {"policy.state_noise": 0.0}
    assert stages["train-residual/LiftPegUpright-v1/full/b42"].expect == {"steps": 48_000}
    res = stages["eval-residual/PlaceSphere-v1/constant_eta/b42"]
    assert res.expect == {"policy.steps": 16_000, "policy.budget": "cpu", "config.execute": SPI_EXECUTE,
                          "policy.guidance": DEFAULT_GUIDANCE, "policy.base_state_noise": noise}
    # a row recorded before runs named their guidance geometry trained with the reference code's
    assert res.assume == {"policy.guidance": "step", "policy.base_state_noise": 0.0}
    # OAR trains under its base's evaluation period, in a run folder that names it: a run made under another
    # period is a different run (kept), never resumed as this one
    train = stages["train-residual/LiftPegUpright-v1/full/b42"]
    assert train.argv[train.argv.index("--execute") + 1] == str(SPI_EXECUTE)
    assert f"__e{SPI_EXECUTE}__" in train.argv[train.argv.index("--out") + 1]
    assert ("__g" in train.argv[train.argv.index("--out") + 1]) == (DEFAULT_GUIDANCE != "step")
    # LeRobot at Stage I's compute: DP 3k, ACT 2k steps (the 1.5k-step rows on main are stale and re-run)
    assert stages["eval-lerobot/StackCube-v1/dp"].expect == {"policy.steps": 3_000, "policy.budget": "cpu"}
    assert stages["eval-lerobot/all/act/PlaceSphere-v1"].expect == {"policy.steps": 2_000, "policy.budget": "cpu"}
    paper = {s.name: s for s in build_plan(ReproduceConfig(profile="paper", only=("table1",), tasks="PegInsertionSide-v1"))}
    assert paper["eval-residual/PegInsertionSide-v1/full/b42"].expect["policy.steps"] == 3_000_000


def test_a_record_made_before_an_expected_entry_existed_stands_for_its_assumed_value(tmp_path):
    from scvla.pipeline.stages import Stage

    out = tmp_path / "r.json"
    s = Stage("eval-residual/x", ["eval"], [out], expect={"policy.guidance": "heading"},
              assume={"policy.guidance": "step"})
    out.write_text(json.dumps({"policy": {}}))  # made before runs named their geometry: it trained with "step"
    assert unmet(s) == {"policy.guidance": ("heading", "step")}
    out.write_text(json.dumps({"policy": {"guidance": "heading"}}))
    assert unmet(s) == {}
    s = Stage("eval-residual/y", ["eval"], [out], expect={"policy.guidance": "step"}, assume={"policy.guidance": "step"})
    out.write_text(json.dumps({"policy": {}}))
    assert unmet(s) == {}
    out.unlink()  # no record at all is never taken for an old one
    assert unmet(s) == {"policy.guidance": ("step", None)}


def test_dry_run_says_a_stage_whose_outputs_exist_resumes(tmp_path, monkeypatch):
    """Demos or a training made by hand with the plan's own command are not listed as work 'to run'."""
    from scvla.pipeline.reproduce import dry_run_label
    from scvla.pipeline.stages import StageRunner, assign_keys

    monkeypatch.chdir(tmp_path)
    stages = build_plan(ReproduceConfig(profile="cpu", only=("table1",), tasks="StackCube-v1"))
    assign_keys(stages)
    by = {s.name: s for s in stages}
    for p in by["demos/StackCube-v1"].outputs:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("{}")
    runner = StageRunner(tmp_path / "stages.json", adopt=adopt_existing)
    needed = runner.needed(stages)
    assert dry_run_label(runner, by["demos/StackCube-v1"], needed) == "resumes"
    assert dry_run_label(runner, by["train-base/StackCube-v1/full/s42"], needed) == "to run"
    run = by["train-base/StackCube-v1/full/s42"]
    for p in run.outputs[:1]:  # a checkpoint without its train_summary: a training cut short, still to run
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("{}")
    assert dry_run_label(runner, run, needed) == "to run"


def test_a_profile_whose_recipe_adds_state_noise_trains_and_refines_bases_in_their_own_folders(monkeypatch):
    """Were the cpu recipe to add state noise, its bases (and the residuals on them) would train in folders that
    name it, never resuming the noise-free runs, and its rows would expect the noise in their records."""
    import dataclasses

    import scvla.pipeline.reproduce as rp

    cpu = PROFILES["cpu"]
    noisy = dataclasses.replace(cpu, base=dataclasses.replace(cpu.base, state_noise=0.1))
    monkeypatch.setitem(rp.PROFILES, "cpu", noisy)
    stages = {s.name: s for s in build_plan(ReproduceConfig(profile="cpu", only=("table1",), tasks="StackCube-v1"))}
    ev = stages["eval-base/StackCube-v1/full/s42"]
    assert ev.argv[ev.argv.index("--checkpoint") + 1] == "runs/base/StackCube-v1__full__s42__noise0.1/checkpoint"
    assert ev.expect["policy.state_noise"] == 0.1 and ev.assume == {"policy.state_noise": 0.0}
    res = stages["train-residual/StackCube-v1/full/b42"]
    assert res.argv[res.argv.index("--base") + 1] == "runs/base/StackCube-v1__full__s42__noise0.1/checkpoint"
    assert "__b42__noise0.1__e" in res.argv[res.argv.index("--out") + 1]
    assert stages["eval-residual/StackCube-v1/full/b42"].expect["policy.base_state_noise"] == 0.1


def test_the_relative_state_group_is_beyond_the_paper_and_only_runs_when_named():
    assert not any("/relative" in s.name for s in build_plan(ReproduceConfig(profile="cpu")))
    stages = build_plan(ReproduceConfig(profile="cpu", only=("relative",), tasks="StackCube-v1"))
    train = next(s for s in stages if s.name == "train-base/StackCube-v1/full/s43/relative")
    assert train.argv[train.argv.index("--data.state-features") + 1] == "relative"
    ev = next(s for s in stages if s.name == "eval-base/StackCube-v1/no_both/s44/relative")
    assert ev.argv[ev.argv.index("--checkpoint") + 1] == "runs/base/StackCube-v1__no_both__s44__relative/checkpoint"
    assert ev.argv[ev.argv.index("--out") + 1] == "results/base_cpu_relative/StackCube-v1__no_both__s44.json"
    assert ev.expect["policy.state_features"] == "relative"


def test_the_1000_demo_group_trains_on_its_own_set_in_its_own_folders_and_adopts_only_its_rows(tmp_path,
                                                                                               monkeypatch):
    """`--only demos1000` (beyond the paper's data): its demos, trainings and rows never share a path with the
    paper's 100-demo ones, and an earlier row is adopted only if it trained on the 1,000-demo set here."""
    from scvla.pipeline.reproduce import DEMOS_STEPS

    monkeypatch.chdir(tmp_path)
    stages = build_plan(ReproduceConfig(only=("demos1000",)))
    by = {s.name: s for s in stages}
    # the tasks it was chosen on (StackCube, then PegInsertionSide: results/dev/preregistration_*_s37_*final_row.md)
    assert [n for n in by if n.startswith("demos/")] == ["demos/StackCube-v1/1000", "demos/PegInsertionSide-v1/1000"]
    assert [n for n in by if n.startswith("train-base/PegInsertionSide")] == [
        f"train-base/PegInsertionSide-v1/{a}/s{k}/relative/demos1000" for a in ("full", "no_both") for k in (42, 43, 44)]
    assert by["demos/StackCube-v1/1000"].argv == ["demos", "--task", "StackCube-v1", "--num", "1000", "--out",
                                                  "data/demos_1000/StackCube-v1"]
    evals = [s for s in stages if s.argv[0] == "eval" and "StackCube" in s.name]
    assert [s.name.split("/")[2:4] for s in evals] == [[a, f"s{k}"] for a in ("full", "no_both") for k in (42, 43, 44)]
    train = by["train-base/StackCube-v1/no_both/s43/relative/demos1000"]
    steps = DEMOS_STEPS["cpu"][1000]
    for flag, value in (("--data-root", "data/demos_1000"), ("--steps", str(steps)),
                        ("--data.state-features", "relative"), ("--policy.ablation", "no_both"),
                        ("--out", "runs/base/StackCube-v1__no_both__s43__relative__demos1000")):
        assert train.argv[train.argv.index(flag) + 1] == value
    assert train.expect == {"steps": steps} and train.needs == ["demos/StackCube-v1/1000"]
    ev = by["eval-base/StackCube-v1/no_both/s43/relative/demos1000"]
    assert ev.outputs == [tmp_path.joinpath("results/base_cpu_relative_demos1000/StackCube-v1__no_both__s43.json")
                          .relative_to(tmp_path)]
    assert ev.expect["policy.demos"] == 1000 and ev.expect["policy.steps"] == steps
    # adoption reads the set the evaluated training reads, not data/demos
    out = ev.outputs[0]
    out.parent.mkdir(parents=True)
    policy = {"tasks": ["StackCube-v1"], "demo_hash": "sha256:big", "demos": 1000}
    out.write_text(json.dumps({"command": shlex.join(["scvla", *ev.argv]), "policy": policy}))
    for folder, h in (("data/demos", "sha256:big"), ("data/demos_1000", "sha256:other")):
        (tmp_path / folder / "StackCube-v1").mkdir(parents=True)
        (tmp_path / folder / "StackCube-v1/manifest.json").write_text(json.dumps({"demo_hash": h}))
    assert not adopt_existing(ev, demos=100, plan=by)  # the 1,000-demo set here is another draw: re-run
    (tmp_path / "data/demos_1000/StackCube-v1/manifest.json").write_text(json.dumps({"demo_hash": "sha256:big"}))
    assert adopt_existing(ev, demos=100, plan=by)
    # the paper's groups never plan it
    assert not [s for s in build_plan(ReproduceConfig()) if "demos1000" in s.name]


def test_the_history_group_trains_two_frame_bases_on_the_1000_demo_set_in_folders_of_their_own(tmp_path, monkeypatch):
    """`--only demos1000_hist2`: the demos1000 recipe with `--data.obs-history 2`, sharing the 1,000-demo set's
    stage but never a run folder or a result file with the one-frame rows; its rows must record the history."""
    monkeypatch.chdir(tmp_path)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("demos1000", "demos1000_hist2")))}
    assert [n for n in by if n.startswith("demos/StackCube")] == ["demos/StackCube-v1/1000"]
    train = by["train-base/StackCube-v1/full/s44/relative/hist2/demos1000"]
    for flag, value in (("--data-root", "data/demos_1000"), ("--data.obs-history", "2"),
                        ("--data.state-features", "relative"),
                        ("--out", "runs/base/StackCube-v1__full__s44__relative__hist2x8__demos1000")):
        assert train.argv[train.argv.index(flag) + 1] == value
    ev = by["eval-base/StackCube-v1/full/s44/relative/hist2/demos1000"]
    assert ev.outputs == [Path("results/base_cpu_relative_hist2_demos1000/StackCube-v1__full__s44.json")]
    assert ev.expect["policy.obs_history"] == 2 and ev.expect["config.execute"] == 8  # the stride is its period
    one_frame = by["eval-base/StackCube-v1/full/s44/relative/demos1000"]
    assert "policy.obs_history" not in one_frame.expect and one_frame.outputs != ev.outputs
    assert len({tuple(s.outputs) for s in by.values()}) == len(by)  # no two stages write the same files


def test_the_recovery_group_makes_its_set_from_the_history_base_of_seed_43_and_trains_on_it(tmp_path, monkeypatch):
    """`--only demos1000_rec`: the recovery set needs the 1,000-demo set and the SPI history base of seed 43 whose
    failures it recovers; its rows train on that set in run folders and result files of their own, and must record
    its 200 recovery demos (a row on another set is re-run, not adopted)."""
    monkeypatch.chdir(tmp_path)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("demos1000_hist2", "demos1000_rec")))}
    rec = by["demos/StackCube-v1/1000rec200"]
    assert rec.needs == ["demos/StackCube-v1/1000", "train-base/StackCube-v1/full/s43/relative/hist2/demos1000"]
    for flag, value in (("--num", "200"), ("--recover-base", "data/demos_1000/StackCube-v1"), ("--seed-start", "1024"),
                        ("--recover-from", "runs/base/StackCube-v1__full__s43__relative__hist2x8__demos1000/checkpoint"),
                        ("--out", "data/demos_1000_rec200/StackCube-v1")):
        assert rec.argv[rec.argv.index(flag) + 1] == value
    train = by["train-base/StackCube-v1/no_both/s44/relative/hist2/demos1000rec200"]
    assert train.needs == [rec.name]
    for flag, value in (("--data-root", "data/demos_1000_rec200"), ("--data.obs-history", "2"), ("--steps", "30000"),
                        ("--out", "runs/base/StackCube-v1__no_both__s44__relative__hist2x8__demos1000rec200")):
        assert train.argv[train.argv.index(flag) + 1] == value
    ev = by["eval-base/StackCube-v1/no_both/s44/relative/hist2/demos1000rec200"]
    assert ev.outputs == [Path("results/base_cpu_relative_hist2_demos1000_rec200/StackCube-v1__no_both__s44.json")]
    assert (ev.expect["policy.demos"], ev.expect["policy.recovery_demos"]) == (1200, 200)
    assert "policy.recovery_demos" not in by["eval-base/StackCube-v1/no_both/s44/relative/hist2/demos1000"].expect
    assert len({tuple(s.outputs) for s in by.values()}) == len(by)
    assert not [s for s in build_plan(ReproduceConfig(only=("demos1000_hist2",))) if "rec" in s.name]


def test_liftpeg_recovery_rows_train_on_raw_state_from_its_own_seed_start(tmp_path, monkeypatch):
    """LiftPegUpright's recovery set (s36 pre-registration): the seed-43 SPI base on its raw-state 1,000 demos,
    rolled out from seed 1100 (its 1,000 used seeds up to 1074), and raw-state one-frame rows in their own folders."""
    monkeypatch.chdir(tmp_path)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("demos1000_rec",), tasks="LiftPegUpright-v1"))}
    rec = by["demos/LiftPegUpright-v1/1000rec200"]
    assert rec.needs == ["demos/LiftPegUpright-v1/1000", "train-base/LiftPegUpright-v1/full/s43/demos1000"]
    for flag, value in (("--seed-start", "1100"), ("--recover-base", "data/demos_1000/LiftPegUpright-v1"),
                        ("--recover-from", "runs/base/LiftPegUpright-v1__full__s43__demos1000/checkpoint")):
        assert rec.argv[rec.argv.index(flag) + 1] == value
    train = by["train-base/LiftPegUpright-v1/full/s42/demos1000rec200"]
    assert "--data.state-features" not in train.argv and "--data.obs-history" not in train.argv
    assert train.argv[train.argv.index("--out") + 1] == "runs/base/LiftPegUpright-v1__full__s42__demos1000rec200"
    ev = by["eval-base/LiftPegUpright-v1/no_both/s44/demos1000rec200"]
    assert ev.outputs == [Path("results/base_cpu_demos1000_rec200/LiftPegUpright-v1__no_both__s44.json")]
    assert not any(s.argv[0] == "eval" and "StackCube" in s.name for s in by.values())


def test_table8_refines_each_tasks_strongest_base_in_a_run_folder_named_after_it(tmp_path, monkeypatch):
    """Table 8's OAR runs refine the README's base of each task: PlaceSphere's shipped-set base, StackCube's and
    LiftPegUpright's recipes beyond the paper's data (the same trainings as their data groups), each residual in a
    folder named after the base it refines, both evaluated on the same 100 test episodes."""
    monkeypatch.chdir(tmp_path)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("table8",)))}
    assert {n.split("/")[1] for n in by if n.startswith("train-residual/")} == {
        "PlaceSphere-v1", "StackCube-v1", "LiftPegUpright-v1"}  # PegInsertionSide's 3M env steps: a GPU job
    for task, base, steps in (("PlaceSphere-v1", "PlaceSphere-v1__full__s42", 500_000),
                              ("StackCube-v1", "StackCube-v1__full__s42__relative__hist2x8__demos1000rec200", 500_000),
                              ("LiftPegUpright-v1", "LiftPegUpright-v1__full__s42__demos1000rec200", 600_000)):
        res = by[f"train-residual/{task}/table8/b42"]
        assert res.argv[res.argv.index("--base") + 1] == f"runs/base/{base}/checkpoint"
        assert res.argv[res.argv.index("--out") + 1] == (
            f"runs/residual/{base.replace('__full__s42', '__full__b42')}__e{SPI_EXECUTE}__table8__s0")
        assert res.expect == {"steps": steps}
        trained = by[res.needs[0]]  # the training that makes that base
        assert trained.outputs[0] == Path(f"runs/base/{base}/checkpoint/config.json")
        for name in (f"eval-base/{task}/table8/s42", f"eval-residual/{task}/table8/b42"):
            assert by[name].argv[by[name].argv.index("--episodes") + 1] == "100"
    ev = by["eval-base/LiftPegUpright-v1/table8/s42"]
    assert (ev.expect["policy.steps"], ev.expect["policy.demos"]) == (30_000, 1200)
    assert ev.outputs == [Path("results/oar_table8/LiftPegUpright-v1__base__s42.json")]
    assert "policy.demos" not in by["eval-base/PlaceSphere-v1/table8/s42"].expect
    assert by["demos/StackCube-v1/1000rec200"].needs[-1] == (
        "train-base/StackCube-v1/full/s43/relative/hist2/demos1000")  # the recovery set's own chain


def test_each_data_group_trains_its_tasks_recipe_at_the_steps_fitted_to_its_demo_count(tmp_path, monkeypatch):
    """A group beyond the paper's data plans only the tasks its recipe was chosen on, each training at the steps
    DEMOS_STEPS fits to the demo count (300 demos: 18k; 1,000: 30k), into folders named by the count."""
    from scvla.pipeline.reproduce import DATA_GROUPS, DEMOS_STEPS

    monkeypatch.chdir(tmp_path)
    for group, recipes in DATA_GROUPS.items():
        stages = build_plan(ReproduceConfig(only=(group,)))
        trained = {s.argv[s.argv.index("--task") + 1] for s in stages if s.argv[0] == "train-base"}
        assert set(recipes) <= trained, group  # (a recovery set also trains the recipe without it)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("demos300",)))}
    train = by["train-base/LiftPegUpright-v1/no_both/s44/demos300"]
    for flag, value in (("--data-root", "data/demos_300"), ("--steps", str(DEMOS_STEPS["cpu"][300])),
                        ("--out", "runs/base/LiftPegUpright-v1__no_both__s44__demos300")):
        assert train.argv[train.argv.index(flag) + 1] == value
    assert "--data.state-features" not in train.argv and DEMOS_STEPS["cpu"][300] == 18_000
    ev = by["eval-base/LiftPegUpright-v1/no_both/s44/demos300"]
    assert ev.outputs == [Path("results/base_cpu_demos300/LiftPegUpright-v1__no_both__s44.json")]
    assert ev.expect["policy.demos"] == 300 and ev.expect["policy.steps"] == 18_000
    assert not [n for n in by if "StackCube" in n or "/relative" in n]


def _curve(path: Path, points: list[tuple[int, float]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"points": [{"step": k, "success": v} for k, v in points]}))


def test_the_plateau_group_trains_past_the_budget_and_tests_the_snapshot_its_curve_chose(tmp_path, monkeypatch):
    """`--only baselines_plateau` (the s31 pre-registration): DP 24k / ACT 16k steps with a checkpoint every 2k, the
    curve on development seeds, then the best development snapshot (ties: the earliest) on the test seeds; that last
    stage exists only once the curve reaches the training's last step."""
    monkeypatch.chdir(tmp_path)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("baselines_plateau",), tasks="PlaceSphere-v1"))}
    assert list(by) == ["demos/PlaceSphere-v1", "train-lerobot/PlaceSphere-v1/dp/24k", "curve/PlaceSphere-v1/dp/24k",
                        "train-lerobot/PlaceSphere-v1/act/16k", "curve/PlaceSphere-v1/act/16k"]
    train = by["train-lerobot/PlaceSphere-v1/act/16k"]
    for flag, value in (("--policy", "act"), ("--budget", "cpu"), ("--steps", "16000"), ("--save-every", "2000"),
                        ("--out", "runs/lerobot/PlaceSphere-v1__act__s42__16k")):
        assert train.argv[train.argv.index(flag) + 1] == value
    curve = by["curve/PlaceSphere-v1/dp/24k"]
    assert curve.needs == ["train-lerobot/PlaceSphere-v1/dp/24k"] and "--seed" not in curve.argv  # development seeds
    assert curve.argv[curve.argv.index("--every") + 1] == "8000"
    assert curve.outputs == [Path("results/dev/PlaceSphere-v1__dp__s42__24k/curve.json")]
    _curve(curve.outputs[0], [(8000, 0.3), (16000, 0.5)])  # a curve made while the training still ran
    assert "eval-lerobot/PlaceSphere-v1/dp/plateau" not in {s.name for s in build_plan(
        ReproduceConfig(only=("baselines_plateau",), tasks="PlaceSphere-v1"))}
    _curve(curve.outputs[0], [(8000, 0.3), (16000, 0.5), (24000, 0.5)])
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("baselines_plateau",), tasks="PlaceSphere-v1"))}
    ev = by["eval-lerobot/PlaceSphere-v1/dp/plateau"]
    assert ev.needs == ["curve/PlaceSphere-v1/dp/24k"] and ev.expect == {"policy.steps": 16000, "policy.budget": "cpu"}
    assert ev.argv[ev.argv.index("--checkpoint") + 1] == "runs/lerobot/PlaceSphere-v1__dp__s42__24k/snapshots/step_0016000"
    assert ev.outputs == [Path("results/baselines_cpu_plateau/PlaceSphere-v1__dp.json")] and "--seed" not in ev.argv
    assert "eval-lerobot/PlaceSphere-v1/act/plateau" not in by
    assert not [s for s in build_plan(ReproduceConfig(only=("baselines",))) if "plateau" in s.name or "curve" in s.name]
    with pytest.raises(ScvlaError, match="cpu profile"):
        ReproduceConfig(profile="paper", only=("baselines_plateau",))


def _episodes(path: Path, successes: list[bool]) -> None:
    """An evaluation record as far as the s40 rule reads it: its success rate and its episodes by seed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"policy": {"kind": "lerobot", "train_seed": 42},
                                "summary": {"success_rate": sum(successes) / len(successes)},
                                "episodes": [{"seed": 3_000_000 + i, "success": x, "length": 100}
                                             for i, x in enumerate(successes)]}))


@pytest.mark.parametrize("binary_wins", [True, False])
def test_the_gripper_rule_tests_dps_best_binary_snapshot_only_where_it_beats_the_continuous_one(
        tmp_path, monkeypatch, binary_wins):
    """The s40 rule (results/dev/preregistration_2026-12-25_s40_dp_gripper.md): once DP's curve is finished, each
    of its snapshots under `--gripper binary` on the development seeds; binary's best snapshot (ties: the earliest),
    paired with the curve's continuous result of the same snapshot, goes to the test seeds only if the interval of
    binary - continuous lies above zero."""
    from scvla.pipeline.reproduce import dp_binary_dev, gripper_choice

    monkeypatch.chdir(tmp_path)
    t = "LiftPegUpright-v1"
    curve = Path("results/dev/LiftPegUpright-v1__dp__s42__24k/curve.json")
    curve.parent.mkdir(parents=True)
    curve.write_text(json.dumps({"points": [{"step": k, "success": 0.0, "source": f"step_{k:07d}.json"}
                                            for k in (8000, 16000, 24000)]}))
    for k in (8000, 16000, 24000):
        _episodes(curve.parent / f"step_{k:07d}.json", [False] * 50)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("baselines_plateau",), tasks=t))}
    dev = by["eval-lerobot/LiftPegUpright-v1/dp/binary/16k"]
    assert dev.outputs == [Path("results/dev/dp_gripper_LiftPegUpright-v1_0016000/binary.json")]
    for flag, value in (("--seed", "3000000"), ("--gripper", "binary"), ("--episodes", "50"),
                        ("--checkpoint", "runs/lerobot/LiftPegUpright-v1__dp__s42__24k/snapshots/step_0016000")):
        assert dev.argv[dev.argv.index(flag) + 1] == value
    assert dev.expect == {"policy.steps": 16000, "config.gripper": "binary"}
    assert "eval-lerobot/LiftPegUpright-v1/dp_binary/plateau" not in by  # its development results are not here yet
    assert not [n for n in by if "/act/binary" in n]  # the rule is DP's
    # binary: 8k 0.02, 16k and 24k tie at 0.40 (or 0.04: too few wins to show anything) -> 16k, the earlier
    high = 20 if binary_wins else 2
    for k, wins in ((8000, 1), (16000, high), (24000, high)):
        _episodes(dp_binary_dev(t, k), [i < wins for i in range(50)])
    step, comparison = gripper_choice(curve, t)
    assert step == 16000 and comparison["diff"] == pytest.approx(high / 50)
    by = {s.name: s for s in build_plan(ReproduceConfig(only=("baselines_plateau",), tasks=t))}
    row = by.get("eval-lerobot/LiftPegUpright-v1/dp_binary/plateau")
    if not binary_wins:
        assert comparison["ci95"][0] <= 0 and row is None
        return
    assert comparison["ci95"][0] > 0 and row.needs == ["eval-lerobot/LiftPegUpright-v1/dp/binary/16k"]
    assert row.outputs == [Path("results/baselines_cpu_plateau/LiftPegUpright-v1__dp_binary.json")]
    assert row.argv[row.argv.index("--gripper") + 1] == "binary" and "--seed" not in row.argv  # the test seeds
    assert row.argv[row.argv.index("--checkpoint") + 1].endswith("step_0016000")
    assert row.expect == {"policy.steps": 16000, "policy.budget": "cpu", "config.gripper": "binary"}


def test_reproduce_plans_again_after_a_pass_so_a_curves_choice_is_evaluated_in_the_same_command(tmp_path, monkeypatch):
    from scvla.pipeline import reproduce

    monkeypatch.chdir(tmp_path)
    passes = []

    def run(self, stages):  # the runner's work, as far as planning sees it: the curves' results appear
        passes.append([s.name for s in stages])
        for s in stages:
            if s.argv[0] == "curve":
                _curve(s.outputs[0], [(4000, 0.2), (8000, 0.3), (12000, 0.3), (16000, 0.1)] if "/act/" in s.name
                       else [(8000, 0.0), (16000, 0.4), (24000, 0.6)])
        return {}

    monkeypatch.setattr(reproduce.StageRunner, "run", run)
    stages = reproduce.run_reproduce(ReproduceConfig(only=("baselines_plateau",), tasks="LiftPegUpright-v1",
                                                     report=False))
    # the two test rows, and DP's three curve snapshots under the s40 rule's `--gripper binary` (development seeds)
    assert len(passes) == 2 and len(passes[1]) == len(passes[0]) + 2 + 3
    chosen = {s.name: s.argv[s.argv.index("--checkpoint") + 1].rsplit("/", 1)[1] for s in stages
              if s.name.endswith("/plateau")}
    assert chosen == {"eval-lerobot/LiftPegUpright-v1/dp/plateau": "step_0024000",
                      "eval-lerobot/LiftPegUpright-v1/act/plateau": "step_0008000"}

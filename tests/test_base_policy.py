"""Stage I on real demos: overfitting, ablations, checkpoints, exact resume, DDP, eval harness."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from scvla.checkpoint import WEIGHTS
from scvla.data import keys
from scvla.data.dataset import DemoDataset
from scvla.errors import ScvlaError
from scvla.eval.rollout import EvalConfig, run_eval
from scvla.policies.loading import load_model, load_policy
from scvla.models.policy_config import PolicyConfig
from scvla.policies.spi import SPIPolicyModel
from scvla.train.base import TrainBaseConfig, train_base

pytestmark = pytest.mark.sim


def test_tiny_model_overfits_real_frames(place_sphere_demos):
    torch.manual_seed(0)
    ds = DemoDataset([place_sphere_demos])
    idx = np.linspace(0, len(ds) - 1, 6).astype(int)
    ds.cfg = dataclasses.replace(ds.cfg, ds_jitter=0)
    batch = ds.batch(idx)
    model = SPIPolicyModel(PolicyConfig(dit_preset="tiny", state_tokens=2), ds.normalizer, ds.instructions)
    noise = torch.randn(len(idx), 16, 7, generator=torch.Generator().manual_seed(1))

    def errors():
        out = model.sample(batch, noise=noise)
        return (float((out["actions"] - batch[keys.ACTION]).abs().mean()),
                float((out["progress"] - batch[keys.PROGRESS]).abs().mean()),
                float((out["delta_state"] - batch[keys.DELTA_STATE]).abs().mean()))

    before = errors()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(600):
        loss = model.loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = errors()
    assert before[0] > 0.4 and before[2] > 0.3, before
    assert after[0] < 0.25, (before, after)  # normalised action error
    assert before[1] > 0.2 and after[1] < 0.1, (before, after)  # progress (in [0, 1])
    assert after[2] < 0.15, (before, after)  # normalised delta-state error


@pytest.mark.parametrize("ablation,extra", [("full", 2), ("no_ds", 1), ("no_progress", 1), ("no_both", 0)])
def test_ablation_changes_query_sequence(place_sphere_demos, ablation, extra):
    ds = DemoDataset([place_sphere_demos])
    m = SPIPolicyModel(PolicyConfig(dit_preset="tiny", ablation=ablation), ds.normalizer, ds.instructions)
    assert m.dit.seq_len == 1 + extra + 16  # [s_t, (q_p), (q_ds), q_a x 16]
    out = m.sample(ds.batch([0, 1]))
    assert (out["progress"] is None) == (ablation in ("no_progress", "no_both"))
    assert (out["delta_state"] is None) == (ablation in ("no_ds", "no_both"))


def _tiny_cfg(demos: Path, out: Path, **kw) -> TrainBaseConfig:
    base = dict(task="PlaceSphere-v1", data_root=demos.parent, out=out, budget="tiny", progress=False,
                policy=PolicyConfig(dit_preset="tiny", state_tokens=2))
    base.update(kw)
    return TrainBaseConfig(**base)


def test_train_checkpoint_resume_exact_and_eval(place_sphere_demos, tmp_path):
    # Straight 40 steps vs 20 steps, "crash", then --resume to 40: identical weights.
    straight = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "straight", steps=40))
    meta = json.loads((straight / "config.json").read_text())
    assert meta["step"] == 40 and meta["done"] and meta["code"]["scvla"]
    assert (straight.parent / "tb").is_dir() and (straight.parent / "train_summary.json").exists()

    # Same weights + same noise -> same actions, after loading from disk.
    policy = load_policy(straight, "PlaceSphere-v1")
    ds = DemoDataset([place_sphere_demos])
    obs = dict(state=ds.episodes[0].state[0], tcp_pose=ds.episodes[0].tcp_pose[0],
               gripper=ds.episodes[0].gripper[:1])
    policy.reseed(3)
    a1 = policy.infer(obs)
    policy2 = load_policy(straight, "PlaceSphere-v1")
    policy2.reseed(3)
    a2 = policy2.infer(obs)
    np.testing.assert_array_equal(a1["actions"], a2["actions"])
    assert a1["actions"].shape == (16, 7) and a1["delta_state"].shape == (7,) and a1["progress"].shape == (1,)
    # --flow-noise 0: one chunk per observation, whatever the noise stream; the default draws another.
    cold = load_policy(straight, "PlaceSphere-v1", noise_scale=0.0)
    chunks = []
    for seed in (3, 4):
        cold.reseed(seed)
        chunks.append(cold.infer(obs)["actions"])
    np.testing.assert_array_equal(chunks[0], chunks[1])
    policy.reseed(4)
    assert not np.array_equal(policy.infer(obs)["actions"], a1["actions"])

    # Eval harness end to end on real ManiSkill, valid JSON.
    out = tmp_path / "eval.json"
    res = run_eval(EvalConfig(checkpoint=straight, task="PlaceSphere-v1", episodes=2, workers=2,
                              max_episode_steps=60, out=out, progress=False))
    data = json.loads(out.read_text())
    assert data == json.loads(json.dumps(res))
    s = data["summary"]
    assert s["episodes"] == 2 and 0.0 <= s["success_rate"] <= 1.0
    assert s["success_ci95"][0] <= s["success_rate"] <= s["success_ci95"][1]
    assert [e["seed"] for e in data["episodes"]] == [1_000_000, 1_000_001]
    assert all(e["length"] <= 60 for e in data["episodes"])
    assert "imagination_ds_pos_err_m" in s and np.isfinite(s["imagination_ds_pos_err_m"])
    assert data["code"]["scvla"] and data["command"]

    # Mismatches are one clear error, not a traceback.
    with pytest.raises(ScvlaError, match="trained on"):
        run_eval(EvalConfig(checkpoint=straight, task="StackCube-v1", episodes=1, workers=1, progress=False))
    with pytest.raises(ScvlaError, match="obs mode"):
        run_eval(EvalConfig(checkpoint=straight, task="PlaceSphere-v1", obs="rgb", episodes=1, workers=1,
                            progress=False))


def test_resume_continues_exactly(place_sphere_demos, tmp_path):
    """Interrupt a run after its step-20 checkpoint; --resume ends with the same weights."""
    straight = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "a", steps=40))
    out_b = tmp_path / "b"
    code = (
        "import sys, scvla.checkpoint as c, scvla.train.base as tb\n"
        "orig = c.save_checkpoint\n"
        "def save_then_die(folder, model, meta, state=None):\n"
        "    orig(folder, model, meta, state)\n"
        "    if meta['step'] == 20: import os; os._exit(9)\n"
        "tb.save_checkpoint = save_then_die\n"
        "from tests.test_base_policy import _tiny_cfg\n"
        "from pathlib import Path\n"
        f"tb.train_base(_tiny_cfg(Path({str(place_sphere_demos)!r}), Path({str(out_b)!r}), steps=40))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], capture_output=True, text=True)
    assert r.returncode == 9, r.stderr[-2000:]
    assert json.loads((out_b / "checkpoint" / "config.json").read_text())["step"] == 20
    resumed = train_base(_tiny_cfg(place_sphere_demos, out_b, steps=40))
    a, _ = load_model(straight)
    b, _ = load_model(resumed)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb
        torch.testing.assert_close(va, vb, rtol=0, atol=0)
    # A finished run is not re-trained, nor is a copy of it in another folder; another config there is refused.
    assert train_base(_tiny_cfg(place_sphere_demos, out_b, steps=40)) == resumed
    shutil.copytree(out_b, tmp_path / "copied")
    assert train_base(_tiny_cfg(place_sphere_demos, tmp_path / "copied", steps=40)) == tmp_path / "copied" / "checkpoint"
    with pytest.raises(ScvlaError, match="another config"):
        train_base(_tiny_cfg(place_sphere_demos, out_b, steps=41))


def test_corrupt_checkpoint_is_a_clear_error(place_sphere_demos, tmp_path):
    ckpt = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "c", steps=2))
    (ckpt / WEIGHTS).write_bytes(b"garbage")
    with pytest.raises(ScvlaError, match="missing or corrupt"):
        load_model(ckpt)
    with pytest.raises(ScvlaError, match="no checkpoint"):
        load_model(tmp_path / "nothing")


def test_ddp_two_processes_gloo(place_sphere_demos, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "scvla.cli", "train-base",
           "--task", "PlaceSphere-v1", "--data-root", str(place_sphere_demos.parent), "--out", str(out),
           "--budget", "tiny", "--steps", "6", "--policy.dit-preset", "tiny", "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr[-3000:]
    meta = json.loads((out / "checkpoint" / "config.json").read_text())
    assert meta["step"] == 6 and meta["done"]
    assert "2 process(es)" in r.stdout


def test_multitask_language_policy(demo_root, tmp_path):
    """One policy on two tasks, conditioned on each episode's instruction (frozen MiniLM)."""
    cfg = TrainBaseConfig(task="PlaceSphere-v1,StackCube-v1", data_root=demo_root, out=tmp_path / "mt",
                          budget="tiny", steps=4, progress=False, policy=PolicyConfig(dit_preset="tiny"))
    ckpt = train_base(cfg)
    model, info = load_model(ckpt)
    assert info.tasks == ["PlaceSphere-v1", "StackCube-v1"]
    assert "language" in info.spi.policy.obs_encoders
    ds = DemoDataset([demo_root / "PlaceSphere-v1", demo_root / "StackCube-v1"])
    batch = ds.batch([0, len(ds) - 1])  # one frame of each task
    tokens = model.obs_tokens(batch)
    assert not torch.allclose(tokens[0, -1], tokens[1, -1]), "the instruction token differs between tasks"
    for task in info.tasks:
        ep = ds.episodes[ds.tasks.index(task) * len(ds.episodes) // 2]
        out = load_policy(ckpt, task).infer(dict(state=ep.state[0], tcp_pose=ep.tcp_pose[0], gripper=ep.gripper[:1]))
        assert out["actions"].shape == (16, 7) and np.isfinite(out["actions"]).all()


def test_ema_weights_and_snapshots(place_sphere_demos, tmp_path):
    """The checkpoint holds the weight average; training itself is untouched by it; snapshots load."""
    from scvla.checkpoint import load_train_state
    from scvla.train.base import ema_decay

    raw = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "raw", steps=40, ema=False))
    avg = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "ema", steps=40, snapshot_every=20))
    meta = json.loads((avg / "config.json").read_text())
    assert meta["weights"] == "ema" and json.loads((raw / "config.json").read_text())["weights"] == "raw"
    raw_model, _ = load_model(raw)
    ema_model, _ = load_model(avg)
    state = load_train_state(avg)
    assert state["ema_n_averaged"] == 40
    for k, v in raw_model.state_dict().items():  # the EMA run trained the very same raw weights
        torch.testing.assert_close(state["raw_weights"][k], v, rtol=0, atol=0)
    diffs = [float((ema_model.state_dict()[k] - v).abs().max()) for k, v in raw_model.state_dict().items()
             if v.dtype.is_floating_point]
    assert max(diffs) > 0, "the average equals the last weights"
    assert ema_decay(0) == 0.0 and abs(ema_decay(15) - (1 - 16 ** -0.75)) < 1e-12 and ema_decay(10**9) == 0.9999
    snaps = sorted(p.name for p in (avg.parent / "snapshots").iterdir())
    assert snaps == ["step_0000020", "step_0000040"]
    last, _ = load_model(avg.parent / "snapshots" / "step_0000040")
    for k, v in ema_model.state_dict().items():
        torch.testing.assert_close(last.state_dict()[k], v, rtol=0, atol=0)


def test_learning_curve_from_snapshots(place_sphere_demos, tmp_path):
    """`scvla curve` evaluates each snapshot once on development seeds and writes table, plot and points."""
    from scvla.eval.curve import CurveConfig, run_curve

    ckpt = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "run", steps=20, snapshot_every=10))
    cfg = CurveConfig(run=ckpt.parent, episodes=1, max_episode_steps=15, out=tmp_path / "curve", progress=False)
    out = run_curve(cfg)
    data = json.loads((out / "curve.json").read_text())
    assert [p["step"] for p in data["points"]] == [10, 20] and [p["samples"] for p in data["points"]] == [80, 160]
    assert all(p["train_seconds"] > 0 for p in data["points"])
    first, last = data["points"]  # each snapshot after the first is paired, episode by episode, with the one before
    assert "vs_previous" not in first and last["vs_previous"]["diff"] == last["success"] - first["success"]
    assert data["still_rising"] == last["vs_previous"]["rising"] == (last["vs_previous"]["ci95"][0] > 0)
    assert "against the previous snapshot" in (out / "curve.md").read_text()
    for p in data["points"]:
        res = json.loads((out / p["source"]).read_text())
        assert [e["seed"] for e in res["episodes"]] == [3_000_000] and res["config"]["seed_range"] == "dev"
    assert (out / "curve.md").read_text().count("\n| 1") == 1 and (out / "curve.png").stat().st_size > 1000
    first = (out / data["points"][0]["source"]).stat().st_mtime_ns
    run_curve(cfg)  # re-running evaluates nothing again
    assert (out / data["points"][0]["source"]).stat().st_mtime_ns == first
    with pytest.raises(ScvlaError, match="development seeds"):
        CurveConfig(run=ckpt.parent, seed=1_000_000)
    both = run_curve(CurveConfig(run=ckpt.parent, episodes=1, max_episode_steps=15, out=tmp_path / "curve",
                                 demo_states=True, demos=place_sphere_demos, progress=False))
    pts = json.loads((both / "curve.json").read_text())["points"]
    assert all(0.0 <= p["demo_success"] <= 1.0 for p in pts)  # each snapshot also ran from its demos' states
    first_demo = json.loads((place_sphere_demos / "manifest.json").read_text())["episodes"][0]["seed"]
    res = json.loads((both / "step_0000010__PlaceSphere-v1__demo_states__n1.json").read_text())
    assert [e["seed"] for e in res["episodes"]] == [first_demo] and "demo states |" in (both / "curve.md").read_text()


def test_the_budget_names_the_model(place_sphere_demos, tmp_path):
    """Without --policy.dit-preset the budget picks the DiT: tiny -> tiny (and paper -> the paper's 1536 x 16)."""
    ckpt = train_base(TrainBaseConfig(task="PlaceSphere-v1", data_root=place_sphere_demos.parent, out=tmp_path / "r",
                                      budget="tiny", steps=1, progress=False))
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["policy"]["dit_preset"] == "tiny" and meta["num_parameters"] < 200_000
    assert PolicyConfig().dit_config().width == 128  # outside training: the cpu preset


def test_dropout_overrides_the_preset_and_is_active_in_training_only():
    from scvla.bench.model_bench import _synthetic_normalizer

    assert PolicyConfig().dit_config().dropout == 0.0 and PolicyConfig(dit_preset="paper").dit_config().dropout == 0.2
    assert PolicyConfig(dit_preset="tiny", dropout=0.5).dit_config().dropout == 0.5
    b, d = 4, 12
    batch = {"observation.state": torch.randn(b, d), "observation.proprio": torch.randn(b, 8),
             "action": torch.randn(b, 16, 7), "action_mask": torch.ones(b, 16), "progress": torch.rand(b, 1),
             "delta_state": torch.randn(b, 7)}
    plain = SPIPolicyModel(PolicyConfig(dit_preset="tiny"), _synthetic_normalizer(d), ["x"])
    dropped = SPIPolicyModel(PolicyConfig(dit_preset="tiny", dropout=0.5), _synthetic_normalizer(d), ["x"])
    with torch.no_grad():  # adaLN-Zero gates start at zero, which would hide every block's output
        for w in plain.parameters():
            w.add_(0.1 * torch.randn_like(w))
    dropped.load_state_dict(plain.state_dict())  # the same weights: dropout has none

    def loss(model, train: bool) -> float:
        model.train(train)
        torch.manual_seed(0)  # the same flow draws for both models
        return model.loss(batch)["loss"].item()

    assert loss(plain, False) == loss(dropped, False)  # evaluation: no dropout
    assert loss(plain, True) != loss(dropped, True)  # training: dropout on



def test_device_cpu_trains_evaluates_and_serves_what_no_flag_does(place_sphere_demos, tmp_path, monkeypatch):
    """Without CUDA, `--device auto` (no flag) is the CPU: `--device cpu` gives the same weights, chunks and served
    replies, and the records name the device that ran."""
    from scvla.checkpoint import weights_hash
    from scvla.eval.factory import PolicySpec, build_policy
    from scvla.serve.sessions import load_served

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # what "no flag" means is this machine's
    plain = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "plain", steps=4))
    cpu = train_base(_tiny_cfg(place_sphere_demos, tmp_path / "cpu", steps=4, device="cpu"))
    assert weights_hash(cpu) == weights_hash(plain)
    meta = json.loads((cpu / "config.json").read_text())
    assert meta["device"] == "cpu" and meta["train_config"]["cfg"]["device"] == "cpu"

    ep = DemoDataset([place_sphere_demos]).episodes[0]
    obs = dict(state=ep.state[0], tcp_pose=ep.tcp_pose[0], gripper=ep.gripper[:1])
    ref = load_policy(plain, "PlaceSphere-v1")
    ref.reseed(3)
    want = ref.infer(obs)["actions"]
    policy = build_policy(PolicySpec("spi", str(cpu), device="cpu"), "PlaceSphere-v1", "state")
    policy.reseed(3)
    np.testing.assert_array_equal(policy.infer(obs)["actions"], want)
    session = load_served(cpu, device=torch.device("cpu")).new_session()
    session.reseed(3)
    np.testing.assert_array_equal(session.step(obs)["actions"], want)
    res = run_eval(EvalConfig(checkpoint=cpu, task="PlaceSphere-v1", episodes=1, workers=1, max_episode_steps=8,
                              device="cpu", out=tmp_path / "e.json", progress=False))
    assert res["config"]["device"] == "cpu" and res["summary"]["episodes"] == 1

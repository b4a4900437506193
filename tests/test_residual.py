"""Stage II (OAR) on real ManiSkill: base + residual policy, residual SAC training, resume, eval, plots.

A tiny base policy is trained on the real PlaceSphere demos first; the residual run uses the
`tiny` SAC budget (reaches gradient updates after 64 warm-up transitions) and 50-step episodes.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from scvla.checkpoint import WEIGHTS, load_train_state, weights_hash
from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.errors import ScvlaError
from scvla.eval.plots import plot_learning_curves, read_curve
from scvla.eval.rollout import EVAL_SEED_START, evaluate, residual_variant, run_episode
from scvla.policies.base import SPI_EXECUTE, ChunkExecutor
from scvla.eval.factory import PolicySpec, build_policy
from scvla.policies.loading import load_policy
from scvla.policies.residual import ResidualPolicy
from scvla.rl import ResidualActor
from scvla.runfolder.variants import DEFAULT_GUIDANCE
from scvla.train.residual import TrainResidualConfig, train_residual
from scvla.runfolder.runlog import training_curves

from tests.conftest import read_csv, residual_cfg

pytestmark = pytest.mark.sim

TASK = "PlaceSphere-v1"
torch.set_num_threads(1)


def _nonzero_actor(seed: int = 0) -> ResidualActor:
    """An actor whose deterministic residual is far from 0 (a fresh one outputs exactly 0)."""
    actor = ResidualActor(hidden=(32, 32))
    with torch.no_grad():
        actor.mean.weight.normal_(0.0, 1.0, generator=torch.Generator().manual_seed(seed))
    return actor.eval()


def test_lam_zero_acts_exactly_like_the_base_policy(tiny_base):
    env = ScvlaEnv(EnvConfig(task=TASK, max_episode_steps=40))
    try:
        actor = _nonzero_actor()
        res0 = ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.0, execute=5)
        res_on = ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.5, execute=5)
        res_rev = ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.5, execute=5, direction="reversed")
        ref = ChunkExecutor(load_policy(tiny_base, TASK), execute=5)
        for p in (res0, res_on, res_rev, ref):
            p.reset()
            p.reseed(7)
        obs, _ = env.reset(seed=7)
        planned_steps = []
        for t in range(30):  # the three see the same observations and the same flow noise
            out, out_on, want = res0.infer_batch([obs]), res_on.infer_batch([obs]), ref.act([obs])
            out_rev = res_rev.infer_batch([obs])
            a0, planned = out.actions[0, 0], bool(out.planned[0])
            np.testing.assert_array_equal(a0, want.actions[0])  # bit for bit, although a_res != 0
            assert a0.dtype == want.actions.dtype and planned == bool(want.planned[0])
            assert np.abs(out.a_res).max() > 0.1
            assert np.abs(out_on.actions[0, 0] - want.actions[0]).max() > 1e-3  # lambda > 0 does change the action
            # reversed: the same residual the other way, a_base - lambda * a_res (within the clip range)
            np.testing.assert_array_equal(out_rev.a_res, out_on.a_res)
            want_rev = np.clip(want.actions[0] - 0.5 * out_on.a_res[0], -1.0, 1.0)
            np.testing.assert_allclose(out_rev.actions[0, 0], want_rev, rtol=0, atol=1e-6)
            if planned:
                planned_steps.append(t)
            obs, *_ = env.step(a0)
        assert planned_steps == [0, 5, 10, 15, 20, 25]  # same re-planning rule as the base

        # Through the shared harness: the same episode record as the plain SPI policy.
        rec_res = run_episode(env, ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.0, execute=5), 11,
                              execute=5)
        rec_base = run_episode(env, load_policy(tiny_base, TASK), 11, execute=5)
        assert rec_res == rec_base
        with pytest.raises(ScvlaError, match="re-plans every 5"):
            run_episode(env, res0, 11, execute=4)
    finally:
        env.close()


def test_a_random_direction_is_one_reflection_per_episode_drawn_from_its_seed(tiny_base):
    actor = _nonzero_actor()
    policy = ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.5, execute=5, direction="random")
    signs = {}
    for seed in (7, 8, 9, 10, 7):
        policy.reseed(seed)
        signs.setdefault(seed, []).append(policy.sign.copy())
    assert all(set(np.unique(s[0])) <= {-1.0, 1.0} and s[0].shape == (1, 7) for s in signs.values())
    np.testing.assert_array_equal(*signs[7])  # a pure function of the episode seed
    assert len({s[0].tobytes() for s in signs.values()}) > 1  # and not one fixed reflection
    env = ScvlaEnv(EnvConfig(task=TASK, max_episode_steps=20))
    try:
        ref = ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.5, execute=5)
        for p in (policy, ref):
            p.reset()
            p.reseed(7)
        obs, _ = env.reset(seed=7)
        out, want = policy.infer_batch([obs]), ref.infer_batch([obs])
        np.testing.assert_array_equal(out.a_res, want.a_res)  # the actor is untouched; only the executed sign
        expected = np.clip(out.a_base[0] + 0.5 * signs[7][0][0] * out.a_res[0], -1.0, 1.0)
        np.testing.assert_allclose(out.actions[0, 0], expected, rtol=0, atol=1e-6)
    finally:
        env.close()
    with pytest.raises(ValueError, match="direction"):
        ResidualPolicy(load_policy(tiny_base, TASK), actor, lam=0.5, direction="sideways")


def _cfg(base: Path, out: Path, **kw) -> TrainResidualConfig:
    return residual_cfg(base, out, **kw)


def test_short_run_logs_checkpoints_and_resumes(residual_run, tmp_path):
    out, ckpt, first = residual_run["out"], residual_run["ckpt"], residual_run["first"]
    # First part: 64 warm-up transitions, updates every 16 from step 80 to 160: 6 rounds of 8.
    assert first["meta"]["step"] == 160 and first["meta"]["updates"] == 48 and first["meta"]["kind"] == "sac_residual"
    assert first["meta"]["ds_horizon"] == 5  # the base's, read back by evaluation and the server
    assert first["state"]["buffer"]["size"] == 160  # every transition, the last ones included
    assert first["weights"]["mean.weight"].abs().max() > 0  # the zero-initialised mean head has learned
    assert [int(r["env_step"]) for r in first["eval"]] == [0, 160]

    # Resumed to 320: 10 more rounds, the buffer continued, the earlier log rows kept as they were.
    meta = json.loads((ckpt / "config.json").read_text())
    state = load_train_state(ckpt)
    assert meta["step"] == 320 and meta["updates"] == 128 and meta["done"]
    assert state["buffer"]["size"] == 320
    assert not torch.equal(load_file(str(ckpt / WEIGHTS))["mean.weight"], first["weights"]["mean.weight"])
    episodes, evals = read_csv(out / "episodes.csv"), read_csv(out / "eval.csv")
    assert [int(r["env_step"]) for r in evals] == [0, 160, 320]
    assert episodes[: len(first["episodes"])] == first["episodes"] and len(episodes) > len(first["episodes"])
    assert len({r["seed"] for r in episodes}) == len(episodes)  # no training seed reused after the resume
    for r in episodes:  # return = sum of (guidance term + r_env - c), c = 1
        assert int(r["length"]) <= 50
        assert float(r["return"]) == pytest.approx(float(r["env_return"]) + float(r["guide_return"]) - int(r["length"]))
    assert any(abs(float(r["guide_return"])) > 0 for r in episodes)

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for f in (out / "tb").glob("events.out.tfevents.*"):
        acc = EventAccumulator(str(f))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
    for tag in ("losses/qf_loss", "losses/actor_loss", "losses/alpha", "charts/reward_guide", "charts/reward_env",
                "charts/reward_penalty", "charts/reward_total", "charts/reward_eta", "charts/lambda", "charts/sps",
                "charts/episode_return", "eval/success_rate", "eval/mean_length", "diagnostics/qf_loss",
                "diagnostics/q_mean", "diagnostics/alpha", "diagnostics/a_res_abs_mean", "diagnostics/a_res_abs_max",
                "diagnostics/guide", "diagnostics/env", "diagnostics/ds_align_err_m", "diagnostics/lam"):
        assert tag in tags, (tag, sorted(tags))

    # diagnostics.csv: one row per 16 steps (training_freq), resumed without gaps or duplicates, and its plot.
    diag = read_csv(out / "diagnostics.csv")
    assert [int(r["env_step"]) for r in diag] == list(range(16, 321, 16))
    upd = [r for r in diag if r["qf_loss"]]  # rows with gradient updates: from step 80 on
    assert int(upd[0]["env_step"]) == 80 and all(float(r["qf_loss"]) >= 0 for r in upd)
    for r in diag:
        assert float(r["a_res_abs_max"]) >= float(r["a_res_abs_mean"]) >= 0
        assert 0 <= float(r["lam"]) <= 0.01 + 1e-12
        assert r["ds_align_err_m"] == "" or float(r["ds_align_err_m"]) >= 0  # empty: no chunk ended in the window
    assert sum(r["ds_align_err_m"] != "" for r in diag) >= len(diag) // 2
    assert float(diag[0]["lam"]) == 0.0  # warm-up: the residual is not executed yet
    assert (out / "diagnostics.png").stat().st_size > 10_000
    assert (out / "curves.png").read_bytes()[:4] == b"\x89PNG"  # the curves so far, redrawn at every evaluation

    # A finished run is not re-run; another config in the same folder is refused. (On a copy: the run is shared.)
    shutil.copytree(out, tmp_path / "run")
    out, ckpt = tmp_path / "run", tmp_path / "run" / "checkpoint"
    mtime = (ckpt / WEIGHTS).stat().st_mtime_ns
    assert train_residual(_cfg(residual_run["base"], out, total_steps=320)) == ckpt
    assert (ckpt / WEIGHTS).stat().st_mtime_ns == mtime
    # One killed after its last checkpoint but before its summary (the plot failed, say) is completed, not
    # left without the train_summary.json its pipeline stage waits for.
    summary = json.loads((out / "train_summary.json").read_text())
    (out / "train_summary.json").unlink()
    (out / "diagnostics.png").unlink()
    assert train_residual(_cfg(residual_run["base"], out, total_steps=320)) == ckpt
    again = json.loads((out / "train_summary.json").read_text())
    assert again["steps"] == 320 and again["updates"] == summary["updates"] and again["eval"] == summary["eval"]
    assert again["resumed_from"] == 320 and again["env_steps_per_s"] is None  # no pace claimed for 0 steps
    assert (out / "diagnostics.png").exists() and json.loads((ckpt / "config.json").read_text())["updates"] == 128
    with pytest.raises(ScvlaError, match="another config"):
        train_residual(_cfg(residual_run["base"], out, total_steps=400, use_guidance=False))
    # a base re-trained in place (same folder, other weights) is refused by name, before anything runs
    meta = json.loads((ckpt / "config.json").read_text())
    meta["train_config"]["base_weights_hash"] = "sha256:0000000000000000"
    (ckpt / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ScvlaError, match="refines other weights .* the base was re-trained"):
        train_residual(_cfg(residual_run["base"], out, total_steps=400))


def test_config_ablations_and_errors(tiny_base, tmp_path):
    cfg = _cfg(tiny_base, tmp_path / "x")
    assert cfg.sac_config().reward.use_guidance and cfg.sac_config().reward.eta_schedule == "reference"
    no_guide = dataclasses.replace(cfg, out=None, use_guidance=False, r_env="sparse")
    assert not no_guide.sac_config().reward.use_guidance
    assert no_guide.run_dir() == Path("runs/residual") / f"{TASK}__no_guidance_sparse__s0"
    assert dataclasses.replace(cfg, eta="constant").sac_config().reward.eta_schedule == "constant"
    with pytest.raises(ScvlaError, match="Did you mean 'constant'"):
        dataclasses.replace(cfg, eta="constnat")
    with pytest.raises(ScvlaError, match="--learning-starts must be >= batch_size"):
        dataclasses.replace(cfg, learning_starts=8).sac_config()  # below the batch size
    with pytest.raises(ScvlaError, match="trained on"):
        train_residual(dataclasses.replace(cfg, task="StackCube-v1"))


def test_checkpoint_evaluates_through_the_harness(residual_run):
    ckpt = residual_run["ckpt"]
    policy = build_policy(PolicySpec("residual", str(ckpt)), TASK, "state")
    assert policy.lam == 0.005 and policy.execute == SPI_EXECUTE  # Table 8's eval scale; the base's period
    torch.testing.assert_close(policy.actor.mean.weight, load_file(str(ckpt / WEIGHTS))["mean.weight"], rtol=0, atol=0)
    assert build_policy(PolicySpec("residual", str(ckpt), residual_scale=0.0), TASK, "state").lam == 0.0
    summary, records = evaluate(PolicySpec("residual", str(ckpt)), EnvConfig(task=TASK, max_episode_steps=40),
                                episodes=2, seed=EVAL_SEED_START, workers=1, progress=False)
    assert summary["episodes"] == 2 and [r["seed"] for r in records] == [EVAL_SEED_START, EVAL_SEED_START + 1]
    assert all(1 <= r["length"] <= 40 for r in records) and "imagination_ds_pos_err_m" in summary
    with pytest.raises(ScvlaError, match="not a residual policy"):
        build_policy(PolicySpec("residual", str(residual_run["base"])), TASK, "state")


def test_eval_residual_scale_zero_is_the_base_and_is_recorded(residual_run, tmp_path):
    from scvla.eval.rollout import EvalConfig, run_eval

    kw = dict(task=TASK, episodes=2, workers=1, max_episode_steps=30, progress=False)
    res = run_eval(EvalConfig(checkpoint=residual_run["ckpt"], residual_scale=0.0, out=tmp_path / "r0.json", **kw))
    base = run_eval(EvalConfig(checkpoint=residual_run["base"], out=tmp_path / "b.json", **kw))
    assert res["policy"]["residual_scale_eval"] == 0.0 and res["config"]["residual_scale"] == 0.0
    assert res["episodes"] == base["episodes"]  # lambda = 0: the base's actions, bit for bit
    default = run_eval(EvalConfig(checkpoint=residual_run["ckpt"], out=tmp_path / "r.json", **kw))
    assert default["policy"]["residual_scale_eval"] == 0.005
    # both records name the weights: the residual the base weights it refined, the base its own (report pairing)
    assert default["policy"]["base_weights_hash"] == base["policy"]["weights_hash"] == weights_hash(residual_run["base"])
    assert default["policy"]["guidance"] == DEFAULT_GUIDANCE
    rev = run_eval(EvalConfig(checkpoint=residual_run["ckpt"], residual_direction="reversed", out=tmp_path / "v.json",
                              **kw))
    assert rev["config"]["residual_direction"] == "reversed" and default["config"]["residual_direction"] == "learned"
    assert rev["policy"]["base_weights_hash"] == default["policy"]["base_weights_hash"]
    binary = run_eval(EvalConfig(checkpoint=residual_run["base"], gripper="binary", out=tmp_path / "g.json", **kw))
    assert binary["config"]["gripper"] == "binary" and base["config"]["gripper"] == "continuous"


def test_learning_curves_png_from_the_csv_logs(residual_run, tmp_path):
    out = residual_run["out"]
    train = read_curve(out, "train", window=2)
    rows = read_csv(out / "episodes.csv")
    assert len(train["env_step"]) == len(rows) and np.all(np.diff(train["env_step"]) >= 0)
    lengths = [float(r["length"]) for r in rows]
    assert train["length"][1] == pytest.approx((lengths[0] + lengths[1]) / 2)  # trailing mean over 2 episodes
    for source in ("train", "eval"):
        png = plot_learning_curves({"OAR": out, "OAR (csv)": out / ("episodes.csv" if source == "train" else
                                                                   "eval.csv")}, tmp_path / f"{source}.png",
                                   source=source, window=2, title="PlaceSphere")
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5_000


def test_result_json_embeds_the_runs_learning_curves(residual_run):
    curves = training_curves(residual_run["out"])
    rows = read_csv(residual_run["out"] / "episodes.csv")
    assert curves["train"]["columns"] == ["env_step", "success", "length"]
    assert [r[2] for r in curves["train"]["rows"]] == [float(r["length"]) for r in rows]
    assert len(curves["eval"]["rows"]) == len(read_csv(residual_run["out"] / "eval.csv")) >= 2
    assert training_curves(residual_run["out"] / "no-such-run") is None
    assert residual_variant({"use_guidance": False, "r_env": "sparse"}) == "no_guidance+sparse"
    assert residual_variant({"eta": "constant"}) == "constant_eta" and residual_variant({}) == "full"


def test_rl_benchmark_runs_the_real_loop_and_reports_ratios(tiny_base, tmp_path, capsys):
    """`scvla bench rl` at a tiny size: every number comes from a real run (no timing is asserted)."""
    from scvla.bench.rl_bench import RLBenchConfig, run_rl_bench

    out = tmp_path / "bench.json"
    res = run_rl_bench(RLBenchConfig(task=TASK, base=tiny_base, budget="tiny", steps=64,
                                     bare_steps=30, update_iters=2, max_episode_steps=20, out=out))
    assert json.loads(out.read_text())["collect_x2_steps_per_s"] == res["collect_x2_steps_per_s"] > 0
    for k in ("bare_steps_per_s", "collect_x1_steps_per_s", "train_x2_steps_per_s", "update_ms_batch32",
              "update_ms_batch1024", "collect_scaling"):
        assert res[k] > 0, k
    from scvla.rl import sac_config_for

    bound = 1 / (1 / res["bare_steps_per_s"] + res["update_ms_batch32"] * sac_config_for(TASK, "tiny").algo.utd / 1e3)
    assert res["bound_steps_per_s"] == pytest.approx(bound)
    assert res["bound_over_train"] == pytest.approx(bound / res["train_x2_steps_per_s"])
    utd, collect_s = sac_config_for(TASK, "tiny").algo.utd, 1 / res["collect_x1_steps_per_s"]
    upd = res["update_ms_batch32"] * utd / 1e3
    assert res["bound1_steps_per_s_batch32"] == pytest.approx(1 / (collect_s + upd))
    assert res["bound2_steps_per_s_batch32"] == pytest.approx(min(2 / (collect_s + upd), 1 / upd))
    assert res["bound2_steps_per_s_batch32"] > res["bound1_steps_per_s_batch32"]
    assert res["table8_hours"]["batch1024"] > 0 and res["table8_total_steps"] == 500_000  # PlaceSphere
    text = capsys.readouterr().out
    assert "ratio to bare" in text and "collection scaling 1 -> 2 workers" in text and "target <= 1.5x" in text
    assert "two cores" in text and "target <= 1.3x" in text and "h at the paper's batch 1024" in text
    with pytest.raises(ScvlaError, match="no base checkpoint"):
        run_rl_bench(RLBenchConfig(task=TASK, base=tmp_path / "missing"))


def test_residual_networks_see_o_w_at_order_one(tiny_base, place_sphere_demos):
    """With the base's dataset statistics, every moving o_w dimension enters actor and critics at O(1)."""
    from scvla.checkpoint import read_meta
    from scvla.data.dataset import DemoDataset
    from scvla.data.normalize import Normalizer
    from scvla.rl import SACAgent, imagination_obs, sac_config_for
    from scvla.rl.sac import OBS_STD_FLOOR, imagination_obs_stats

    norm = Normalizer.from_dict(read_meta(tiny_base)["normalizer"])
    stats = imagination_obs_stats(norm.proprio.mean, norm.proprio.std, norm.delta_state.mean, norm.delta_state.std)
    ds = DemoDataset([place_sphere_demos])
    eps = ds.episodes
    # o_w on the demo frames, with the training targets standing in for ds_hat / p_hat
    rows = [ds[i] for i in range(0, len(ds), 3)]
    o_w = imagination_obs(
        np.stack([eps[int(ds.index[i, 0])].tcp_pose[int(ds.index[i, 1])] for i in range(0, len(ds), 3)]),
        np.stack([eps[int(ds.index[i, 0])].gripper[int(ds.index[i, 1])] for i in range(0, len(ds), 3)]),
        norm.delta_state.unnormalize(np.stack([r["delta_state"].numpy() for r in rows])),
        np.stack([r["progress"].numpy() for r in rows]))
    raw_std = o_w.std(0)
    assert raw_std[8:11].max() < 0.05, "ds_hat position is centimetres in raw units"
    agent = SACAgent(sac_config_for(TASK, "tiny").override(obs_norm="base_stats"), obs_stats=stats)
    x = torch.from_numpy(o_w)
    for net in (agent.actor, agent.critic):
        z = net.norm(x).numpy()
        moving = raw_std > 10 * OBS_STD_FLOOR
        assert np.all(np.abs(z.mean(0)[moving]) < 2.5) and np.all((z.std(0)[moving] > 0.2) & (z.std(0)[moving] < 5))
    torch.testing.assert_close(agent.actor.norm.std, torch.from_numpy(stats[1]))
    # the paper's recipe keeps raw units: no normalisation layer at all
    assert isinstance(SACAgent(sac_config_for(TASK, "tiny")).actor.norm, torch.nn.Identity)


def test_recipes_critic_inputs_and_scales(tiny_base, tmp_path):
    from scvla.rl.config import sac_config_for, spread_scales

    cfg = _cfg(tiny_base, tmp_path / "x")
    assert cfg.sac_config().algo.obs_norm == "base_stats" and cfg.sac_config().algo.critic_input == "base_raw_res"
    paper = dataclasses.replace(cfg, recipe="paper", obs_norm="base_stats", critic_input="base_raw_res")
    assert paper.sac_config().algo.obs_norm == "none" and paper.sac_config().algo.critic_input == "executed"
    assert dataclasses.replace(paper, guide_origin="heading").guidance == "step"  # the reference code's geometry
    assert dataclasses.replace(cfg, guide_origin="heading").guidance == "heading"
    std = np.array([0.06, 0.05, 0.08, 0.01, 0.02, 0.3, 1.0])
    assert spread_scales(std) == (0.00950, 0.00475)
    spread = dataclasses.replace(cfg, residual_scale_rule="spread").sac_config(action_std=std).schedule
    assert (spread.residual_scale_train, spread.residual_scale_eval) == (0.0095, 0.00475)
    table8 = sac_config_for("PegInsertionSide-v1", "cpu").schedule
    assert (table8.residual_scale_train, table8.residual_scale_eval) == (0.1, 0.03)
    other = sac_config_for("PickCube-v1", "cpu", action_std=std).schedule  # outside Table 8: spread scales
    assert other.residual_scale_train == 0.0095 and other.total_steps == 40_000  # and StackCube's schedule
    with pytest.raises(KeyError, match="not in Table 8"):
        sac_config_for("PickCube-v1", "cpu")
    from scvla.rl import SACAgent

    agent = SACAgent(sac_config_for(TASK, "tiny").override(critic_input="base_raw_res"))
    a_base, a_res = torch.full((2, 7), 0.5), torch.full((2, 7), 0.25)
    assert torch.equal(agent.critic_action(a_base, a_res, 0.01), torch.cat([a_base, a_res], -1))


def test_diagnose_reads_the_run_and_sees_a_critic_blind_to_the_residual(residual_run, tmp_path):
    from scvla.train.diagnose import DiagnoseConfig, _buffer, _load, critic_report, diagnose, findings, run_diagnose

    out = tmp_path / "diagnosis.json"
    [rep] = run_diagnose(DiagnoseConfig(runs=(str(residual_run["out"]),), out=str(out), samples=64))
    assert json.loads(out.read_text())["runs"][0]["findings"] == rep["findings"]
    r, c = rep["reward"], rep["critic"]
    assert rep["task"] == TASK and rep["steps"] == 320 and rep["critic_input"] == "base_raw_res"
    base_meta = json.loads((residual_run["base"] / "config.json").read_text())
    assert rep["demo_hash"] == "+".join(d["demo_hash"] for d in base_meta["demos"]) and rep["demo_hash"]
    assert rep["base_weights_hash"] and rep["base_weights_hash"].startswith("sha256:")
    assert r["guide_term"] + r["env"] + r["penalty"] == pytest.approx(r["total"], abs=1e-5)  # the logged terms add up
    assert r["penalty"] == -1.0 and sum(r["share"].values()) == pytest.approx(1.0, abs=2e-3)
    assert c["states"] == 64 and c["q_std_over_residuals"] > 0 and c["td_error_rms"] > 0
    assert c["eval_action_change"] == pytest.approx([c["lam_eval"] * a for a in c["a_res_abs_mean"]], abs=1e-4)

    # Plant the two failures the report is for: critics whose first layer ignores a_res (inputs 23..29 of
    # [o_w 16 | a_base 7 | a_res 7]), and an actor whose residual is exactly zero.
    meta, sac, agent, state = _load(residual_run["out"])
    with torch.no_grad():
        for q in (agent.critic.q1, agent.critic.q2):
            q[0].weight[:, 23:30] = 0.0
        agent.actor.mean.weight.zero_()
        agent.actor.mean.bias.zero_()
    blind = critic_report(agent, sac, _buffer(sac, state), samples=64)
    assert blind["q_std_over_residuals"] == pytest.approx(0.0, abs=1e-6)
    assert blind["q_gain_policy_vs_zero"] == pytest.approx(0.0, abs=1e-6)
    assert blind["eval_action_change"] == [0.0] * 7 and blind["a_res_saturated_frac"] == 0.0
    assert "below its TD error" in findings(None, blind)[0]

    with pytest.raises(ScvlaError, match="not a Stage II residual run"):
        diagnose(residual_run["base"].parent)
    with pytest.raises(ScvlaError, match="no Stage II checkpoint"):
        diagnose(tmp_path)


def test_a_chunk_level_residual_trains_records_its_decisions_and_evaluates_held(tiny_base, tmp_path):
    """`--residual-hold`: the replay marks one decision per base chunk, updates run on them, and the checkpoint's
    policy (evaluation, the server) holds its residual for the chunk as training did."""
    from scvla.policies.residual import load_residual_policy

    execute = 4
    ckpt = train_residual(_cfg(tiny_base, tmp_path / "held", total_steps=192, residual_hold=True, execute=execute))
    meta, state = json.loads((ckpt / "config.json").read_text()), load_train_state(ckpt)
    assert meta["sac"]["residual_hold"] is True and meta["updates"] > 0
    decision = np.asarray(state["buffer"]["decision"])
    assert 0 < decision.sum() < len(decision)  # held rows between the decisions
    assert decision.mean() == pytest.approx(1 / execute, abs=0.1)  # ~one per chunk (more where episodes restart)
    from scvla.train.diagnose import diagnose

    c = diagnose(tmp_path / "held", samples=16)["critic"]  # on decision states, against their chunk targets
    assert c["states"] == 16 and c["td_error_rms"] > 0 and c["q_std_over_residuals"] > 0
    pol = load_residual_policy(ckpt, TASK)
    assert pol.hold and pol.execute == execute
    env = ScvlaEnv(EnvConfig(task=TASK, max_episode_steps=12))
    try:
        pol.lam = 0.5
        obs, _ = env.reset(seed=EVAL_SEED_START)
        got = []
        for _ in range(8):
            out = pol.infer_batch([obs])
            got.append(out.a_res[0].copy())
            obs, *_ = env.step(out.actions[0, 0])
        for k in range(8):  # within a chunk the residual is the one drawn at its start
            np.testing.assert_array_equal(got[k], got[k - k % execute])
    finally:
        env.close()
    with pytest.raises(ScvlaError, match="drop --n-step"):
        _cfg(tiny_base, tmp_path / "bad", residual_hold=True, n_step=3)


def test_an_async_learner_run_trains_resumes_and_repeats_itself(tiny_base, tmp_path):
    """--learner async: the updates in a second process, collection one training period behind them. (One env, in
    this process: the learner is the only child, which keeps the test's three runs cheap.)"""
    base = tiny_base
    ckpt = train_residual(_cfg(base, tmp_path / "a", total_steps=192, learner="async", num_envs=1))
    meta, state = json.loads((ckpt / "config.json").read_text()), load_train_state(ckpt)
    assert meta["step"] == 192 and meta["updates"] == 64  # the same rounds as the loop's own (8 of 8)
    assert state["agent"]["num_updates"] == 64  # the learner's agent, drained at the checkpoint
    assert state["buffer"]["size"] == 192 and "collect_generator" in state
    weights = load_file(str(ckpt / WEIGHTS))
    # A fixed schedule: the same run again gives the same weights.
    again = train_residual(_cfg(base, tmp_path / "b", total_steps=192, learner="async", num_envs=1))
    assert weights_hash(again) == weights_hash(ckpt)
    assert weights["mean.weight"].abs().max() > 0  # the learner's updates reached the checkpoint
    # It resumes like any run, and a sync resume of it is refused as another config.
    with pytest.raises(ScvlaError, match="another config"):
        train_residual(_cfg(base, tmp_path / "a", total_steps=320, num_envs=1))
    train_residual(_cfg(base, tmp_path / "a", total_steps=320, learner="async", num_envs=1))
    meta = json.loads((ckpt / "config.json").read_text())
    assert meta["step"] == 320 and meta["updates"] == 128 and meta["done"]
    assert [int(r["env_step"]) for r in read_csv(tmp_path / "a" / "eval.csv")] == [0, 160, 192, 320]
    diag = read_csv(tmp_path / "a" / "diagnostics.csv")
    # the round due at step 80 comes back at the next period boundary, so its losses land in the row of step 96
    assert int([r for r in diag if r["qf_loss"]][0]["env_step"]) == 96

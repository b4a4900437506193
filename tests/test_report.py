"""The report generator rebuilds the tables from stored JSON alone."""

import json

import pytest

from scvla.models.dit import DIT_PRESETS
from scvla.eval.report import ReportConfig, write_report
from scvla.eval.rows import fig6_groups, load_results, recipe_label, row_key
from scvla.policies.base import SPI_EXECUTE
from scvla.profiles import PROFILES

pytestmark = pytest.mark.unit

TASKS = ["StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"]


NOISE = PROFILES["cpu"].base.state_noise  # a row made today: its base trained with today's cpu recipe


def _result(task, ablation, successes, lengths):
    n = len(successes)
    ok = [l for s, l in zip(successes, lengths) if s]
    return dict(kind="eval", task=task,
                policy=dict(kind="spi", ablation=ablation, budget="cpu", steps=12000, tasks=[task], state_noise=NOISE,
                            train_code=dict(commit="abc1234def")),
                summary=dict(episodes=n, successes=sum(successes), success_rate=sum(successes) / n,
                             success_ci95=[0.1, 0.9], mean_length_success=sum(ok) / len(ok) if ok else None),
                config=dict(seed=1000000, episodes=n), code=dict(commit="fed9876cba", dirty=True),
                episodes=[dict(seed=1000000 + i, success=bool(x), length=l) for i, (x, l) in enumerate(zip(successes, lengths))])


def test_report_from_stored_json(tmp_path):
    root = tmp_path / "results"
    (root / "base_cpu").mkdir(parents=True)
    for i, t in enumerate(TASKS):
        (root / "base_cpu" / f"{t}__full.json").write_text(json.dumps(_result(t, "full", [1, 1, 0, 1], [100, 120, 800, 140])))
    (root / "base_cpu" / "StackCube-v1__no_both.json").write_text(json.dumps(_result("StackCube-v1", "no_both", [0, 1], [800, 90])))
    (root / "notes.json").write_text("{not json")  # ignored, not fatal
    out = write_report(ReportConfig(results=root))
    text = out.read_text()
    row = next(l for l in text.splitlines() if l.startswith("| ours: SC-VLA (SPI) (per-task, cpu budget)"))
    assert row.count("0.75 [0.30, 0.95] (n=4)") == 4 and row.endswith("| 0.75 |")  # Wilson interval of 3/4
    length_rows = [l for l in text.splitlines() if l.startswith("| ours: SC-VLA (SPI)")]
    assert "120 (n=3)" in length_rows[1]
    gr = next(l for l in text.splitlines() if l.startswith("| ours: flow-matching DiT"))
    assert "0.50 [0.09, 0.91] (n=2)" in gr and gr.endswith("| — |")  # three tasks missing: no average
    assert "| paper: SC-VLA (SPI) | 0.96 | 1.00 | 0.82 | 0.50 | 0.82 |" in text
    assert "| full | 0.82 | 0.75 | 0.75 | 0.75 | 0.75 | 0.75 |" in text
    assert "| w/o both | 0.72 | 0.50 | — | — | — | — |" in text
    # every source names the commit that trained it and the one that evaluated it
    assert "| `abc1234def` | `fed9876cba` (uncommitted changes) |" in text


def test_report_lerobot_rows_come_first(tmp_path):
    root = tmp_path / "results"
    (root / "baselines_cpu").mkdir(parents=True)
    (root / "base_cpu").mkdir(parents=True)
    (root / "base_cpu" / "PlaceSphere-v1__full.json").write_text(json.dumps(_result("PlaceSphere-v1", "full", [1], [100])))
    for ptype, succ, steps in (("diffusion", [1, 0], 3000), ("act", [0, 0], 2000), ("diffusion", [1, 1], 24000)):
        r = _result("PlaceSphere-v1", "", succ, [130, 500])
        r["policy"] = dict(kind="lerobot", policy_type=ptype, budget="cpu", steps=steps, tasks=["PlaceSphere-v1"])
        (root / "baselines_cpu" / f"PlaceSphere-v1__{ptype}_{steps}.json").write_text(json.dumps(r))
    lines = write_report(ReportConfig(results=root)).read_text().splitlines()
    ours = [l for l in lines if l.startswith("| ours:")]
    assert ours[0].startswith("| ours: Diffusion Policy (LeRobot) (per-task, cpu budget) | — | 0.50")
    # trained beyond the budget's steps (a learning curve's snapshot): its own row, never pooled with the budget's
    assert ours[1].startswith("| ours: Diffusion Policy (LeRobot) (per-task, cpu budget, 24k steps) | — | 1.00")
    assert ours[2].startswith("| ours: ACT (LeRobot) (per-task, cpu budget) | — | 0.00")
    assert ours[3].startswith("| ours: SC-VLA (SPI) (per-task")
    assert "| paper: ACT (per-task) | 198 | 126 | 203 | 230 | 189 |" in lines


def _residual(task, variant, steps, successes, curve):
    r = _result(task, "full", successes, [100] * len(successes))
    r["policy"] = dict(kind="residual", variant=variant, budget="cpu", steps=steps, tasks=[task], base_state_noise=NOISE,
                       curves=dict(train=dict(columns=["env_step", "success", "length"], rows=curve),
                                   eval=dict(columns=["env_step", "success_rate", "mean_length"],
                                             rows=[[0.0, 0.5, 300.0], [20000.0, 0.7, 200.0], [30000.0, 0.9, 150.0]])))
    return r


def test_report_fig6_from_embedded_curves(tmp_path):
    root = tmp_path / "results"
    (root / "oar").mkdir(parents=True)
    curve = [[100.0 * i, float(i % 2), 100.0 + i] for i in range(30)]
    for name, variant, steps, succ in (("a", "full", 40000, [1, 1]), ("b", "no_guidance+sparse", 24000, [0, 1]),
                                       ("c", "constant_eta", 24000, [0, 0])):
        (root / "oar" / f"{name}.json").write_text(json.dumps(_residual("PlaceSphere-v1", variant, steps, succ, curve)))
    text = write_report(ReportConfig(results=root)).read_text()
    png = root / "figures" / "fig6_PlaceSphere-v1.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig6 = [l for l in text.splitlines() if l.startswith("| PlaceSphere |")]
    assert len(fig6) == 3 and "SC-VLA (OAR)" in fig6[0] and "figures/fig6_PlaceSphere-v1.png" in fig6[0]
    assert any("w/o guidance reward (sparse r_env) | 24000 | 0.50" in l and "| 0.70 at 20000 steps |" in l for l in fig6)
    # the 40k run is the cpu budget's default: no steps suffix; 24k runs get their own rows in Table 1
    assert any(l.startswith("| ours: SC-VLA (SPI, OAR) (per-task, cpu budget) |") for l in text.splitlines())
    assert any("(per-task, cpu budget, 24k RL steps)" in l for l in text.splitlines())
    # a variant run under another execution period says so, and is set beside no full run of today's period
    old = _residual("PlaceSphere-v1", "constant_eta", 16000, [1, 0], curve)
    old["config"]["execute"] = SPI_EXECUTE - 3
    (root / "oar" / "d.json").write_text(json.dumps(old))
    fig6 = [l for l in write_report(ReportConfig(results=root)).read_text().splitlines() if l.startswith("| PlaceSphere |")]
    (row,) = [l for l in fig6 if f"execute {SPI_EXECUTE - 3} | 16000" in l]
    assert "| — |" in row
    # full runs on two bases are two rows and two lines of the figure, each ablation beside its own base's run
    from scvla.eval.report import _fig6_label

    runs = []
    for name, seed, variant in (("e", 42, "full"), ("f", 43, "full"), ("g", 43, "constant_eta")):
        r = _residual("StackCube-v1", variant, 40000 if variant == "full" else 16000, [1, 0], curve)
        r["policy"]["train_seed"] = seed
        if seed == 43:
            r["policy"]["curves"]["eval"]["rows"][0] = [0.0, 0.25, 300.0]
        (root / "oar" / f"{name}.json").write_text(json.dumps(r))
        runs.append(r)
    assert len({_fig6_label(r) for r in runs}) == 3
    assert len(fig6_groups(runs)["StackCube-v1"]) == 3
    lines = [l for l in write_report(ReportConfig(results=root)).read_text().splitlines() if l.startswith("| StackCube |")]
    (g,) = [l for l in lines if "constant" in l.lower()]
    assert "base s43" in g and "| 0.25 at 0 steps |" in g


def _write(root, name, r):
    (root / name).parent.mkdir(parents=True, exist_ok=True)
    (root / name).write_text(json.dumps(r))


def test_three_seed_rows_paired_comparisons_and_summary_json(tmp_path):
    """Rows pool their training seeds; comparisons pair by (training seed, eval seed); other demo sets are refused."""
    root = tmp_path / "results"
    full = {42: [1] * 18 + [0] * 2, 43: [1] * 16 + [0] * 4, 44: [1] * 17 + [0] * 3}
    dit = {42: [1] * 10 + [0] * 10, 43: [1] * 8 + [0] * 12, 44: [1] * 9 + [0] * 11}
    for seed in (42, 43, 44):
        for ablation, table in (("full", full), ("no_both", dit)):
            r = _result("StackCube-v1", ablation, table[seed], [100] * 20)
            r["policy"].update(train_seed=seed, demo_hash="sha256:aaaa")
            _write(root, f"base_cpu/StackCube-v1__{ablation}__s{seed}.json", r)
        r = _result("PlaceSphere-v1", "full", [1] * 20, [100] * 20)
        r["policy"].update(train_seed=seed, demo_hash="sha256:bbbb")
        _write(root, f"base_cpu/PlaceSphere-v1__full__s{seed}.json", r)
        r = _result("PlaceSphere-v1", "no_both", [1] * 20, [100] * 20)
        r["policy"].update(train_seed=seed, demo_hash="sha256:cccc")  # another draw of demos
        _write(root, f"base_cpu/PlaceSphere-v1__no_both__s{seed}.json", r)
    dev = _result("StackCube-v1", "no_ds", [1] * 20, [100] * 20)
    dev["config"]["seed"] = 3_000_000  # development seeds never reach the tables
    _write(root, "dev/StackCube-v1__no_ds.json", dev)
    text = write_report(ReportConfig(results=root)).read_text()
    summary = json.loads((root / "summary.json").read_text())
    row = next(r for r in summary["rows"] if r["method"] == "spi" and r["task"] == "StackCube-v1")
    assert row["seeds"] == [42, 43, 44] and row["episodes"] == 60 and row["demo_hash"] == "sha256:aaaa"
    assert row["success_per_seed"] == [0.9, 0.8, 0.85] and abs(row["success_mean"] - 0.85) < 1e-12
    assert row["success_ci95"][0] < 0.85 < row["success_ci95"][1]
    assert {r["method"] for r in summary["rows"]} == {"spi", "dit"}  # the dev-seed no_ds result is not a row
    assert "3 seeds x 20" in text
    (c,) = summary["comparisons"]
    assert (c["a"], c["b"], c["task"]) == ("spi/full", "dit/no_both", "StackCube-v1")
    assert abs(c["diff"] - (0.85 - 0.45)) < 1e-12 and c["ci95"][0] > 0 and c["p_value"] < 0.001
    assert c["verdict"] == "reproduced" and c["pairs"] == 60
    assert any("PlaceSphere" in x and "demo sets differ" in x for x in summary["refused"])
    assert "**reproduced**" in text


def test_dev_study_options_are_paired_with_their_base(tmp_path):
    """A results/dev/<study>/ folder with base.json: each other result there is compared with it, paired by seed."""
    root = tmp_path / "results"
    base = _result("StackCube-v1", "full", [1, 0, 0, 1, 0, 1], [100, 800, 800, 120, 800, 90])
    option = _result("StackCube-v1", "full", [1, 1, 0, 1, 1, 1], [90, 200, 800, 100, 300, 80])
    for r in (base, option):
        r["policy"]["train_seed"] = 42
        r["episodes"] = [dict(e, seed=e["seed"] + 2_000_000) for e in r["episodes"]]  # dev seeds 3,000,000..
        r["config"]["seed"] = 3_000_000
    option["policy"]["kind"] = "residual"
    option["policy"].update(variant="full", steps=320,
                            curves={"train": {"columns": ["env_step", "success", "length"], "rows": [[64, 0, 800]]}})
    _write(root, "dev/oar_StackCube_b42/base.json", base)
    _write(root, "dev/oar_StackCube_b42/critic_x.json", option)
    _write(root, "dev/oar_StackCube_b42/critic_y.json", dict(option, policy=dict(option["policy"], steps=640)))
    text = write_report(ReportConfig(results=root)).read_text()
    assert not (root / "figures").exists() or not list((root / "figures").glob("fig6_*"))  # dev runs: no Fig. 6
    c, _ = json.loads((root / "summary.json").read_text())["dev_comparisons"]
    assert (c["study"], c["option"], c["seeds"]) == ("oar_StackCube_b42", "critic_x", [3_000_000, 3_000_005])
    assert abs(c["diff"] - 2 / 6) < 1e-12 and c["pairs"] == 6 and c["discordant"] == 2
    assert c["success"] == 5 / 6 and c["base_success"] == 3 / 6
    assert "| oar_StackCube_b42 | critic_x | StackCube-v1 | 3000000..3000005 | 0.83 / 0.50 | +0.33" in text


def test_a_row_on_a_recorded_demo_set_drops_legacy_unrecorded_results(tmp_path):
    """A legacy result (no demo hash, other draw) never pools with, or blocks, the rows on the fixed demos."""
    root = tmp_path / "results"
    legacy = _result("PlaceSphere-v1", "full", [1] * 10, [100] * 10)
    legacy["policy"].update(kind="residual", base_state_noise=NOISE, variant="full", steps=40_000)  # legacy residual results carry no train seed either
    new = _result("PlaceSphere-v1", "full", [1] * 5 + [0] * 5, [100] * 10)
    new["policy"].update(kind="residual", base_state_noise=NOISE, variant="full", steps=40_000, train_seed=42, demo_hash="sha256:bbbb")
    base = _result("PlaceSphere-v1", "full", [0] * 10, [100] * 10)
    base["policy"].update(train_seed=42, demo_hash="sha256:bbbb")
    _write(root, "oar_cpu/PlaceSphere-v1__full.json", legacy)
    _write(root, "oar_cpu/PlaceSphere-v1__full__b42.json", new)
    _write(root, "base_cpu/PlaceSphere-v1__full__s42.json", base)
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    oar = next(r for r in summary["rows"] if r["method"] == "spi_oar")
    assert oar["seeds"] == [42] and oar["success_mean"] == 0.5 and oar["demo_hash"] == "sha256:bbbb"
    (c,) = [c for c in summary["comparisons"] if c["a"] == "spi_oar/full"]
    assert c["diff"] == 0.5 and c["pairs"] == 10
    # made under another execution period, the legacy result does not come back as a row of its own either
    legacy["config"]["execute"] = SPI_EXECUTE - 3
    _write(root, "oar_cpu/PlaceSphere-v1__full.json", legacy)
    write_report(ReportConfig(results=root))
    rows = json.loads((root / "summary.json").read_text())["rows"]
    assert [r["seeds"] for r in rows if r["method"] == "spi_oar"] == [[42]]


def test_rows_under_another_execution_period_are_kept_apart_and_never_compared_across(tmp_path):
    """An OAR row trained when the base re-planned every 5 steps is not compared with a base row re-evaluated at 8."""
    root = tmp_path / "results"
    oar = _result("PlaceSphere-v1", "full", [1] * 10, [100] * 10)
    oar["policy"].update(kind="residual", base_state_noise=NOISE, variant="full", steps=40_000, train_seed=42, demo_hash="sha256:bbbb")
    oar["config"]["execute"] = SPI_EXECUTE - 3
    base = _result("PlaceSphere-v1", "full", [0] * 10, [100] * 10)
    base["policy"].update(train_seed=42, demo_hash="sha256:bbbb")
    base["config"]["execute"] = SPI_EXECUTE
    _write(root, "oar_cpu/PlaceSphere-v1__full__b42.json", oar)
    _write(root, "base_cpu/PlaceSphere-v1__full__s42.json", base)
    text = write_report(ReportConfig(results=root)).read_text()
    summary = json.loads((root / "summary.json").read_text())
    assert not summary["comparisons"]
    assert any("only under other settings (today's;" in x for x in summary["refused"])
    assert f"(per-task, cpu budget, execute {SPI_EXECUTE - 3})" in text  # the stale row shows its own period
    old_base = dict(base, config=dict(base["config"], execute=SPI_EXECUTE - 3))
    _write(root, "base_cpu/PlaceSphere-v1__full__s42.json", old_base)  # both under the old period: compared
    write_report(ReportConfig(results=root))
    (c,) = json.loads((root / "summary.json").read_text())["comparisons"]
    assert c["diff"] == 1.0 and c["profile"] == "cpu"


def test_rows_of_another_stage1_recipe_are_their_own_rows_compared_only_within_it(tmp_path):
    """Bases trained with another state noise than the cpu recipe's are kept apart from today's: the table shows
    them as their own row, and SPI vs plain DiT (and OAR vs its base) is compared within each recipe, never across."""
    root = tmp_path / "results"
    other = 0.1 if NOISE == 0 else None  # None: an evaluation made before they named it (so: no noise)
    for noise, tag in ((NOISE, ""), (other, "__other")):
        spi = _result("PlaceSphere-v1", "full", [1] * 10 if tag == "" else [1] * 5 + [0] * 5, [100] * 10)
        dit = _result("PlaceSphere-v1", "no_both", [0] * 10, [100] * 10)
        for r in (spi, dit):
            r["policy"].update(train_seed=42, demo_hash="sha256:bbbb", state_noise=noise)
            if noise is None:
                del r["policy"]["state_noise"]
        _write(root, f"base_cpu/PlaceSphere-v1__full__s42{tag}.json", spi)
        _write(root, f"base_cpu/PlaceSphere-v1__no_both__s42{tag}.json", dit)
    text = write_report(ReportConfig(results=root)).read_text()
    summary = json.loads((root / "summary.json").read_text())
    assert len([r for r in summary["rows"] if r["method"] == "spi"]) == 2  # never pooled into one row
    label = "state noise 0.1" if NOISE == 0 else "no state noise"
    assert f"(per-task, cpu budget, {label})" in text and "(per-task, cpu budget)" in text
    assert sorted(c["diff"] for c in summary["comparisons"]) == [0.5, 1.0]  # one comparison within each recipe
    oar = _result("PlaceSphere-v1", "full", [1] * 10, [100] * 10)
    oar["policy"].update(kind="residual", variant="full", steps=40_000, train_seed=42, demo_hash="sha256:bbbb",
                         base_state_noise=other)
    _write(root, "oar_cpu/PlaceSphere-v1__full__b42.json", oar)  # refines a base of the other recipe
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    (c,) = [c for c in summary["comparisons"] if c["a"].startswith("spi_oar")]
    assert c["diff"] == 0.5  # against the base row of its own recipe (today's would give 0.0)


def test_diagnosis_files_become_a_section(tmp_path):
    root = tmp_path / "results"
    (root / "oar_cpu").mkdir(parents=True)
    (root / "base_cpu").mkdir()
    (root / "base_cpu" / "StackCube-v1__full.json").write_text(json.dumps(_result("StackCube-v1", "full", [1, 0], [90, 800])))
    critic = dict(q_std_over_residuals=0.2, td_error_rms=0.5, eval_action_change=[0.002] * 7,
                  base_action_std=[0.1] * 7, a_res_imagination_cos=0.3, a_base_imagination_cos=0.4)
    run = dict(run="StackCube-v1__full__b42__s0", steps=40000, critic=critic,
               reward=dict(share=dict(penalty=0.7, guide_term=0.1, env=0.2)))
    (root / "oar_cpu" / "diagnosis.json").write_text(json.dumps(dict(kind="diagnosis", runs=[run])))
    # The same run folder re-made on another demo set (a diagnosis now records it): both rows, told apart.
    (root / "oar_cpu" / "shipped").mkdir()
    (root / "oar_cpu" / "shipped" / "diagnosis.json").write_text(json.dumps(dict(
        kind="diagnosis", runs=[dict(run, demo_hash="sha256:0123456789abcdef")])))
    text = write_report(ReportConfig(results=root)).read_text()
    rows = [l for l in text.splitlines() if l.startswith("| StackCube-v1__full__b42__s0 |")]
    assert rows == [f"| StackCube-v1__full__b42__s0 | {demos} | 40000 | 70% / 10% / 20% | 0.200 / 0.500 | "
                    f"0.0020 / 0.100 (2.0%) | +0.30 (+0.40) | oar_cpu/{where}diagnosis.json |"
                    for demos, where in (("unrecorded", ""), ("sha256:0123456789abcdef", "shipped/"))]


def test_oar_is_paired_only_with_the_base_weights_it_refined(tmp_path):
    """An OAR result names the base weights it refined; a base row of the same seed that evaluated other weights
    (the base was re-trained since) is not its pair, in the tables and in development studies alike."""
    root = tmp_path / "results"
    for seed, evaluated, refined in ((42, "sha256:w42", "sha256:w42"), (43, "sha256:new43", "sha256:old43")):
        base = _result("StackCube-v1", "full", [1, 0] * 10, [100] * 20)
        base["policy"].update(train_seed=seed, demo_hash="sha256:aaaa", weights_hash=evaluated)
        _write(root, f"base_cpu/StackCube-v1__full__s{seed}.json", base)
        oar = _result("StackCube-v1", "full", [1] * 20, [90] * 20)
        oar["policy"] = dict(kind="residual", variant="full", budget="cpu", steps=40000, tasks=["StackCube-v1"],
                             base_state_noise=NOISE,
                             train_seed=seed, demo_hash="sha256:aaaa", base_weights_hash=refined)
        _write(root, f"oar_cpu/StackCube-v1__full__b{seed}.json", oar)
        if seed == 43:  # the same mismatch inside a development study: no comparison is drawn
            for name, r in (("base", base), ("opt", oar)):
                r = json.loads(json.dumps(r))
                r["config"]["seed"] = 3_000_000
                r["episodes"] = [dict(e, seed=e["seed"] + 2_000_000) for e in r["episodes"]]
                _write(root, f"dev/oar_StackCube_b43/{name}.json", r)
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    (c,) = [c for c in summary["comparisons"] if c["a"].startswith("spi_oar")]
    assert c["seeds"] == 1 and c["pairs"] == 20 and abs(c["diff"] - 0.5) < 1e-12  # seed 42 alone
    assert any("base seed(s) [43]" in x and "other base weights" in x for x in summary["refused"])
    assert not summary.get("dev_comparisons")


@pytest.mark.parametrize("control", ["reversed", "random"])
def test_a_residual_control_is_its_own_row_compared_with_the_learned_one(tmp_path, control):
    """`--residual-direction reversed|random`: its own row (same method, variant full_<control>), paired with the
    learned direction on the same base seeds and episodes, and no line of Fig. 6."""
    root = tmp_path / "results"
    curve = [[100.0 * i, float(i % 2), 100.0 + i] for i in range(30)]
    for seed in (42, 43):
        base = _result("StackCube-v1", "full", [1, 0] * 10, [100] * 20)
        base["policy"].update(train_seed=seed, demo_hash="sha256:aaaa")
        _write(root, f"base_cpu/StackCube-v1__full__s{seed}.json", base)
        for direction, successes in (("learned", [1, 1] * 10), (control, [0, 0] * 10)):
            oar = _residual("StackCube-v1", "full", 40000, successes, curve)
            oar["policy"].update(train_seed=seed, demo_hash="sha256:aaaa")
            oar["config"]["residual_direction"] = direction
            _write(root, f"oar_cpu/StackCube-v1__full__b{seed}__{direction}.json", oar)
    text = write_report(ReportConfig(results=root)).read_text()
    summary = json.loads((root / "summary.json").read_text())
    oar_rows = {r["variant"]: r for r in summary["rows"] if r["method"] == "spi_oar"}
    assert sorted(oar_rows) == ["full", f"full_{control}"] and oar_rows[f"full_{control}"]["success_mean"] == 0.0
    assert f"| ours: control: SC-VLA (SPI, OAR), residual {control} (per-task, cpu budget) |" in text
    by = {(c["a"], c["b"]): c for c in summary["comparisons"]}
    c = by[("spi_oar/full", f"spi_oar/full_{control}")]
    assert c["diff"] == 1.0 and c["seeds"] == 2 and c["pairs"] == 40
    assert by[("spi_oar/full", "spi/full")]["diff"] == 0.5  # the learned direction against its base, as before
    assert by[(f"spi_oar/full_{control}", "spi/full")]["diff"] == -0.5  # and the control against the base
    assert all(r["config"]["residual_direction"] == "learned"
               for r in fig6_groups(load_results(root))["StackCube-v1"])


def test_oar_under_another_guidance_geometry_is_its_own_row_and_not_compared(tmp_path):
    from scvla.runfolder.variants import DEFAULT_GUIDANCE, GUIDE_ORIGINS

    other = next(g for g in GUIDE_ORIGINS if g != DEFAULT_GUIDANCE)
    root = tmp_path / "results"
    base = _result("StackCube-v1", "full", [1, 0] * 10, [100] * 20)
    base["policy"].update(train_seed=42, demo_hash="sha256:aaaa")
    _write(root, "base_cpu/StackCube-v1__full__s42.json", base)
    for name, guidance in (("a", DEFAULT_GUIDANCE), ("b", other)):
        oar = _result("StackCube-v1", "full", [1] * 20, [90] * 20)
        oar["policy"] = dict(kind="residual", variant="full", budget="cpu", steps=40000, tasks=["StackCube-v1"],
                             base_state_noise=NOISE,
                             train_seed=42, demo_hash="sha256:aaaa", guidance=guidance)
        _write(root, f"oar_cpu/{name}.json", oar)
    text = write_report(ReportConfig(results=root)).read_text()
    assert f"(per-task, cpu budget, {other} guidance)" in text
    summary = json.loads((root / "summary.json").read_text())
    assert len([c for c in summary["comparisons"] if c["a"].startswith("spi_oar")]) == 1  # today's geometry only


def test_a_row_never_pools_demo_sets_and_keeps_the_shipped_one(tmp_path):
    """Seeds re-run on the shipped set replace, never join, the seeds trained on another machine's set."""
    from scvla.data.shipped import shipped_hash

    shipped = shipped_hash(["StackCube-v1"])
    root = tmp_path / "results"
    for seed, h, ok in ((42, shipped, [1] * 8 + [0] * 2), (43, "sha256:old0", [1] * 2 + [0] * 8),
                        (44, "sha256:old0", [1] * 2 + [0] * 8)):
        r = _result("StackCube-v1", "full", ok, [100] * 10)
        r["policy"].update(train_seed=seed, demo_hash=h)
        _write(root, f"base_cpu/StackCube-v1__full__s{seed}.json", r)
    for seed, h in ((42, "sha256:old1"), (43, "sha256:old2"), (44, "sha256:old2")):  # no shipped set among them
        r = _result("PlaceSphere-v1", "full", [1] * 10, [100] * 10)
        r["policy"].update(train_seed=seed, demo_hash=h)
        _write(root, f"base_cpu/PlaceSphere-v1__full__s{seed}.json", r)
    text = write_report(ReportConfig(results=root)).read_text()
    rows = {r["task"]: r for r in json.loads((root / "summary.json").read_text())["rows"]}
    sc, ps = rows["StackCube-v1"], rows["PlaceSphere-v1"]
    assert sc["seeds"] == [42] and sc["success_mean"] == 0.8 and sc["demo_hash"] == shipped
    assert [x["source"] for x in sc["left_out"]] == ["base_cpu/StackCube-v1__full__s43.json",
                                                     "base_cpu/StackCube-v1__full__s44.json"]
    assert ps["seeds"] == [43, 44] and ps["demo_hash"] == "sha256:old2"  # else the set with the most seeds
    assert "Left out of their rows" in text and "`base_cpu/PlaceSphere-v1__full__s42.json`: trained on sha256:old1" in text


def test_milestones_become_a_section_only_for_rows_whose_every_seed_recorded_them(tmp_path):
    root = tmp_path / "results"
    reached = {42: {"grasped": 0.9, "on_cube_b": 0.3}, 43: {"grasped": 0.7, "on_cube_b": 0.5}}
    for seed, m in reached.items():
        r = _result("StackCube-v1", "full", [1] * 4 + [0] * 6, [100] * 10)
        r["policy"].update(train_seed=seed, demo_hash="sha256:aaaa")
        r["summary"]["milestones_reached"] = m
        _write(root, f"base_cpu/StackCube-v1__full__s{seed}.json", r)
        r = _result("StackCube-v1", "no_both", [1] * 2 + [0] * 8, [100] * 10)
        r["policy"].update(train_seed=seed, demo_hash="sha256:aaaa")
        if seed == 42:  # one seed evaluated before milestones were recorded: the row shows none
            r["summary"]["milestones_reached"] = m
        _write(root, f"base_cpu/StackCube-v1__no_both__s{seed}.json", r)
    dev = _result("StackCube-v1", "full", [1] * 3 + [0] * 7, [100] * 10)
    dev["config"]["seed"] = 3_000_000
    dev["summary"]["milestones_reached"] = {"grasped": 0.6, "on_cube_b": 0.4}
    _write(root, "dev/milestones_e8/StackCube-v1__full__s42.json", dev)
    dev["summary"]["failures_at_end"] = {"grasped": 0.5, "on_cube_b": 0.25}  # recorded since `milestones_at_end`
    _write(root, "dev/milestones_e8/StackCube-v1__full__s43.json", dev)
    text = write_report(ReportConfig(results=root)).read_text()
    dev_part = text.split("## Development seeds: where episodes stop", 1)[1]
    assert ("`dev/milestones_e8/StackCube-v1__full__s42.json` | StackCube | 3000000..3000009 | grasped 0.60, "
            "on_cube_b 0.40 | - | 0.30 |") in dev_part
    assert ("`dev/milestones_e8/StackCube-v1__full__s43.json` | StackCube | 3000000..3000009 | grasped 0.60, "
            "on_cube_b 0.40 | 7: grasped 0.50, on_cube_b 0.25 | 0.30 |") in dev_part
    section = text.split("## Where episodes stop", 1)[1].split("\n## ", 1)[0]
    (line,) = [x for x in section.splitlines() if x.startswith("| ours")]
    assert "StackCube | 2 | grasped 0.80, on_cube_b 0.40 | 0.40 |" in line and "SPI" in line
    rows = json.loads((root / "summary.json").read_text())["rows"]
    by = {r["method"]: r["milestones_reached"] for r in rows}
    assert by["spi"] == pytest.approx({"grasped": 0.8, "on_cube_b": 0.4}) and by["dit"] is None
    (root / "dev/milestones_e8/StackCube-v1__full__s42.json").unlink()
    (root / "dev/milestones_e8/StackCube-v1__full__s43.json").unlink()
    (root / "base_cpu/StackCube-v1__full__s43.json").unlink()
    (root / "base_cpu/StackCube-v1__no_both__s43.json").unlink()
    for p in (root / "base_cpu").glob("*.json"):
        d = json.loads(p.read_text())
        d["summary"].pop("milestones_reached", None)
        p.write_text(json.dumps(d))
    assert "where episodes stop" not in write_report(ReportConfig(results=root)).read_text().lower()


@pytest.mark.parametrize("key, value, scope", [("gripper", "latch", "gripper latch"),
                                               ("flow_noise", 0.5, "flow noise 0.5")])
def test_an_evaluation_under_another_execution_option_is_its_own_row(tmp_path, key, value, scope):
    root = tmp_path / "results"
    default = {"gripper": "continuous", "flow_noise": 1.0}[key]
    for seed in (42, 43):
        for i, option in enumerate((default, value)):
            r = _result("StackCube-v1", "full", [1] * 5 + [0] * 5, [100] * 10)
            r["policy"].update(train_seed=seed, demo_hash="sha256:aaaa")
            r["config"][key] = option
            _write(root, f"base_cpu/StackCube-v1__full__s{seed}__{i}.json", r)
    write_report(ReportConfig(results=root))
    rows = json.loads((root / "summary.json").read_text())["rows"]
    assert sorted(r["scope"] for r in rows) == ["per-task, cpu budget", f"per-task, cpu budget, {scope}"]
    assert all(r["seeds"] == [42, 43] for r in rows)


def test_relative_state_rows_stand_apart_paired_with_their_raw_twin_and_show_their_gap(tmp_path):
    root = tmp_path / "results"
    (root / "a").mkdir(parents=True)
    for seed in (42, 43):
        raw = _result("StackCube-v1", "full", [0, 0, 1, 0, 0, 0], [800] * 2 + [150] + [800] * 3)
        rel = _result("StackCube-v1", "full", [1, 1, 1, 1, 0, 1], [120] * 6)
        for r, feats, w in ((raw, "raw", "w_raw"), (rel, "relative", "w_rel")):
            r["policy"] |= dict(state_features=feats, train_seed=seed, demo_hash="sha256:x", weights_hash=f"{w}{seed}")
            (root / "a" / f"{feats}_s{seed}.json").write_text(json.dumps(r))
    demo = _result("StackCube-v1", "full", [1] * 4, [110] * 4)
    demo["policy"] |= dict(state_features="relative", train_seed=42, demo_hash="sha256:x", weights_hash="w_rel42")
    demo["config"] |= dict(states="demos", seed_range="demo")
    (root / "a" / "demo_states.json").write_text(json.dumps(demo))
    text = write_report(ReportConfig(results=root)).read_text()
    rel_row = next(l for l in text.splitlines() if "relative state (beyond the paper)" in l and l.startswith("| ours"))
    assert "0.83" in rel_row  # 5/6 per seed; the demo-state run is not pooled into the test row
    cmp_line = next(l for l in text.splitlines() if "relative state features beat" in l)
    assert "+0.67" in cmp_line  # 5/6 - 1/6, paired on both seeds
    summary = json.loads((root / "summary.json").read_text())
    (gap,) = summary["generalisation_gap"]
    assert gap["demo_states"] == 1.0 and gap["new_states"] == pytest.approx(5 / 6)
    assert gap["gap"] == pytest.approx(1 / 6) and "Generalisation: the demos' own initial states" in text


def test_rows_on_more_demonstrations_stand_apart_and_are_compared_only_within_their_data(tmp_path):
    """A base trained on 1,000 demos per task is its own row ('beyond the paper's data'), never pooled with (or
    dropped for) the 100-demo row of the same method; SPI and the plain DiT on 1,000 are compared with each other."""
    root = tmp_path / "results"
    for seed in (42, 43):
        for ablation, wins in (("full", [1, 1, 1, 0]), ("no_both", [1, 0, 0, 0])):
            for demos, folder, h in ((None, "base_cpu_relative", "sha256:small"),
                                     (1000, "base_cpu_relative_demos1000", "sha256:large")):
                r = _result("StackCube-v1", ablation, wins if demos else [0, 0, 0, 0], [120] * 4)
                r["policy"] |= dict(state_features="relative", train_seed=seed, demo_hash=h)
                if demos:
                    r["policy"]["demos"] = demos
                _write(root, f"{folder}/StackCube-v1__{ablation}__s{seed}.json", r)
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    scopes = {(r["variant"], r["scope"]): r for r in summary["rows"]}
    big = "per-task, cpu budget, relative state (beyond the paper), 1,000 demos (beyond the paper's data)"
    assert set(scopes) == {(v, sc) for v in ("full", "no_both")
                           for sc in ("per-task, cpu budget, relative state (beyond the paper)", big)}
    assert scopes[("full", big)]["success_mean"] == 0.75 and scopes[("full", big)]["seeds"] == [42, 43]
    assert not scopes[("full", big)]["left_out"]
    (cmp,) = [c for c in summary["comparisons"] if c["a"] == "spi/full" and "1,000 demos" in c.get("setting", "")]
    assert cmp["b"] == "dit/no_both" and cmp["diff"] == 0.5 and cmp["pairs"] == 8
    # ... and each against its 100-demo twin on the same test episodes: what the data buys (other demo sets by design)
    data = {c["a"]: c for c in summary["comparisons"] if "beat the paper's 100" in c["claim"]}
    assert set(data) == {"spi/full on 1,000 demos", "dit/no_both on 1,000 demos"}
    assert data["spi/full on 1,000 demos"]["diff"] == 0.75 and data["spi/full on 1,000 demos"]["pairs"] == 8
    assert data["spi/full on 1,000 demos"]["b"] == "spi/full on 100 demos"


def test_table8_runs_stand_apart_paired_with_their_own_bases_per_base_and_pooled(tmp_path):
    """results/oar_table8/: each OAR run against its base's 100-episode re-evaluation, never in Table 1's rows."""
    root = tmp_path / "results"
    rng = __import__("numpy").random.default_rng(0)
    table1 = _result("PlaceSphere-v1", "full", [1, 1], [130, 128])
    table1["policy"].update(train_seed=42, weights_hash="sha256:b42")
    _write(root, "base_cpu/PlaceSphere-v1__full__s42.json", table1)
    for seed in (42, 43):
        ok = [bool(x) for x in rng.random(100) < 0.95]
        base = _result("PlaceSphere-v1", "full", ok, [130 + int(x) for x in rng.integers(-5, 5, 100)])
        base["policy"].update(train_seed=seed, weights_hash=f"sha256:b{seed}")
        oar = _residual("PlaceSphere-v1", "full", 500_000, ok, [[1000.0, 1.0, 120.0]])
        oar["episodes"] = [dict(e, length=e["length"] - 15) for e in base["episodes"]]  # 15 steps shorter each
        oar["policy"].update(train_seed=seed, base_weights_hash=f"sha256:b{seed}", budget="paper", batch_size=256,
                             learner="async")
        _write(root, f"oar_table8/PlaceSphere-v1__base__s{seed}.json", base)
        _write(root, f"oar_table8/PlaceSphere-v1__full__b{seed}.json", oar)
    text = write_report(ReportConfig(results=root)).read_text()
    summary = json.loads((root / "summary.json").read_text())
    comps = summary["oar_table8"]
    assert [c["base_seeds"] for c in comps] == [[42], [43], [42, 43]]
    for c in comps:
        assert c["length_diff"] == pytest.approx(-15) and c["diff"] == 0 and c["verdict"] == "not shown"
        assert c["length_rel"] == pytest.approx(-15 / c["base_length_on_pairs"])
        assert c["shorter_verdict"] == "reproduced" and (c["batch_size"], c["learner"]) == (256, "async")
    assert all(c["base_recipe"] == "the paper's (100 demos)" for c in comps)
    lift = _result("LiftPegUpright-v1", "full", [True], [200])  # a base beyond the paper's data names its recipe
    lift["policy"].update(demos=1200, recovery_demos=200)
    assert recipe_label(lift) == ("1,000 demos (beyond the paper's data), + 200 recovery demos (DAgger with the "
                                  "planner, beyond the paper's data)")
    assert ("## OAR at Table 8's env steps" in text
            and "| PlaceSphere | 42, 43 | the paper's (100 demos) | 500,000 | 256 | async |" in text)
    # the 100-episode base re-evaluations do not join Table 1's row of seed 42 (n stays 2)
    row = next(r for r in summary["rows"] if r["method"] == "spi" and r["task"] == "PlaceSphere-v1")
    assert row["episodes"] == 2 and row["sources"] == ["base_cpu/PlaceSphere-v1__full__s42.json"]
    assert not any(r["scope"].startswith("per-task, paper") for r in summary["rows"])
    assert (root / "figures" / "table8_PlaceSphere-v1.png").exists()


def test_training_curves_carry_the_length_of_successes_for_the_table8_figures(tmp_path):
    """The embedded eval curve over successes skips an evaluation without one (its length of successes is empty)."""
    from scvla.runfolder.runlog import training_curves

    (tmp_path / "eval.csv").write_text("env_step,episodes,success_rate,mean_length,mean_length_success,lam\n"
                                       "0,20,0.5,150.0,125.0,0.005\n50000,20,0.0,200.0,,0.005\n")
    curves = training_curves(tmp_path)
    assert curves["eval"]["rows"] == [[0.0, 0.5, 150.0], [50000.0, 0.0, 200.0]]
    assert curves["eval_successes"] == dict(columns=["env_step", "success_rate", "mean_length_success"],
                                            rows=[[0.0, 0.5, 125.0]])


def test_table3_keeps_each_recipe_in_its_own_rows(tmp_path):
    """Table 3 (SPI ablations) shows the paper-protocol rows under the paper's names, and a recipe beyond the paper
    (relative state, 1,000 demos) in rows of its own: never one row's value replaced by another recipe's."""
    root = tmp_path / "results"
    plain = _result("StackCube-v1", "full", [1, 0, 0, 0], [120] * 4)
    rel = _result("StackCube-v1", "full", [1, 1, 1, 0], [120] * 4)
    rel["policy"] |= dict(state_features="relative", demos=1000, demo_hash="sha256:large")
    _write(root, "base_cpu/StackCube-v1__full.json", plain)
    _write(root, "base_cpu_relative_demos1000/StackCube-v1__full.json", rel)
    text = write_report(ReportConfig(results=root)).read_text()
    table3 = text.split("## Table 3")[1].split("\n## ")[0].splitlines()
    assert "| full | 0.82 | 0.25 | — | — | — | — |" in table3
    assert "| w/o both | 0.72 | — | — | — | — | — |" in table3  # the paper's block lists every variant
    beyond = [l for l in table3 if "1,000 demos" in l]
    assert beyond == ["| full (cpu budget, relative state (beyond the paper), 1,000 demos (beyond the paper's data)) "
                      "| 0.82 | 0.75 | — | — | — | — |"]


def test_a_scope_names_each_setting_so_twins_are_found_without_parsing_its_text():
    """`row_key`'s scope keeps one note per setting: a 1,000-demo relative-state row with a 2-frame history finds its
    100-demo twin (same features and history) and its raw-state twin by setting name; tables print the same text."""
    r = _result("StackCube-v1", "full", [1, 0], [120] * 2)
    r["policy"] |= dict(state_features="relative", demos=1000, obs_history=2, history_stride=8)
    *_, scope = row_key(r)
    assert str(scope) == ("per-task, cpu budget, relative state (beyond the paper), 2-frame state history every 8 "
                          "steps (beyond the paper), 1,000 demos (beyond the paper's data)")
    assert [what for what, _ in scope.notes] == ["features", "history", "demos"]
    twin = _result("StackCube-v1", "full", [1, 0], [120] * 2)
    twin["policy"] |= dict(state_features="relative", obs_history=2, history_stride=8)
    assert scope.without("demos") == row_key(twin)[2] and scope.note("history") is not None
    assert scope.without("features", "history", "demos") == row_key(_result("StackCube-v1", "full", [1], [120]))[2]
    assert not scope.without("features", "history", "demos").notes  # the paper's protocol: no notes


def test_a_row_on_a_recovery_set_is_its_own_row_paired_with_the_same_recipe_without_recovery_demos(tmp_path):
    """A base trained on 1,000 demos + 200 recovery demos (`scvla demos --recover-from`) is labelled so, not as
    "1,200 demos", and is paired with the same recipe on the 1,000 demos alone (the demo sets differ by design; the
    pairs are the same training seeds on the same test episodes), never with the 100-demo row."""
    root = tmp_path / "results"
    for seed in (42, 43):
        for folder, wins, extra in (("base_cpu_relative_hist2_demos1000", [1, 0, 0, 0], dict(demos=1000)),
                                    ("base_cpu_relative_hist2_demos1000_rec200", [1, 1, 1, 0],
                                     dict(demos=1200, recovery_demos=200, demo_hash="sha256:rec"))):
            r = _result("StackCube-v1", "full", wins, [120] * 4)
            r["policy"] |= dict(state_features="relative", obs_history=2, history_stride=8, train_seed=seed,
                                demo_hash="sha256:large") | extra
            _write(root, f"{folder}/StackCube-v1__full__s{seed}.json", r)
    *_, scope = row_key(json.loads((root / "base_cpu_relative_hist2_demos1000_rec200/StackCube-v1__full__s42.json")
                                   .read_text()))
    assert scope.note("demos") == ", 1,000 demos (beyond the paper's data)"
    assert scope.note("recovery") == ", + 200 recovery demos (DAgger with the planner, beyond the paper's data)"
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    (cmp,) = [c for c in summary["comparisons"] if "recovery demos help" in c["claim"]]
    assert cmp["a"] == "spi/full + 200 recovery demos" and cmp["b"] == "spi/full without them"
    assert cmp["diff"] == 0.5 and cmp["pairs"] == 8


def test_a_row_with_a_state_history_is_paired_with_its_one_frame_twin_on_the_same_demos(tmp_path):
    """A 2-frame-history row on 1,000 demos is its own row, paired with the same recipe on one frame (same demo set,
    same seeds and test episodes), and never with a row on other demos."""
    root = tmp_path / "results"
    for seed in (42, 43):
        for hist, folder, wins in ((1, "base_cpu_relative_demos1000", [1, 0, 0, 0]),
                                   (2, "base_cpu_relative_hist2_demos1000", [1, 1, 1, 0])):
            r = _result("StackCube-v1", "full", wins, [120] * 4)
            r["policy"] |= dict(state_features="relative", demos=1000, train_seed=seed, demo_hash="sha256:large")
            if hist > 1:
                r["policy"] |= dict(obs_history=hist, history_stride=8)
            _write(root, f"{folder}/StackCube-v1__full__s{seed}.json", r)
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    (cmp,) = [c for c in summary["comparisons"] if "beats one state frame" in c["claim"]]
    assert cmp["a"] == "spi/full with a 2-frame state history every 8 steps" and cmp["b"] == "spi/full on one state frame"
    assert cmp["diff"] == 0.5 and cmp["pairs"] == 8


def test_each_stage1_and_lerobot_row_states_its_training_compute(tmp_path):
    root = tmp_path / "results"
    (root / "base_cpu").mkdir(parents=True)
    for t in TASKS:  # the paper's protocol on every task: same steps, batch and time, so one line
        r = _result(t, "full", [1, 0], [100, 800])
        r["policy"].update(train_seconds=1800.0)  # a result made before batch sizes were recorded
        (root / "base_cpu" / f"{t}__full.json").write_text(json.dumps(r))
    for seed, secs in ((42, 3600.0), (43, 10800.0)):  # a longer recipe, batch recorded
        r = _result("StackCube-v1", "no_both", [1, 1], [100, 110])
        r["policy"].update(steps=30000, batch_size=64, train_seed=seed, train_seconds=secs, demos=1000)
        (root / "base_cpu" / f"StackCube-v1__no_both__s{seed}.json").write_text(json.dumps(r))
    text = write_report(ReportConfig(results=root)).read_text()
    section = text.split("## Training compute per row")[1].split("\n## ")[0]
    rows = [l for l in section.splitlines() if l.startswith("| ours:")]
    assert len(rows) == 2
    assert ("| StackCube, PlaceSphere, LiftPegUpright, PegInsertion | 1 | 12,000 x 32 (the budget's batch) | 0.38M "
            "| 0.5 h |") in next(l for l in rows if "SC-VLA (SPI)" in l)
    assert "| StackCube | 2 | 30,000 x 64 | 1.92M | 2.0 h |" in next(l for l in rows if "flow-matching DiT" in l)
    paper = PROFILES["paper"]
    assert f"{paper.lerobot.steps:,} x {paper.lerobot.batch_size}" in section  # the paper's budgets beside ours


def test_success_against_the_number_of_demonstrations_is_one_curve_per_recipe(tmp_path):
    """Bases that differ only in their demo count (and the samples fitted to it) are one curve: test rows with their
    interval, development studies per seed; a count another result of the same set records fills in an older
    result's; another recipe, a recovery set or a curve's snapshot is not a point of it."""
    root = tmp_path / "results"
    for seed in (42, 43):  # test rows: 100 demos at the budget, 1,000 at 30k steps
        r = _result("StackCube-v1", "full", [1, 0, 0, 0], [100, 800, 800, 800])
        r["policy"].update(train_seed=seed, demo_hash="sha256:ship")
        _write(root, f"base_cpu/StackCube-v1__full__s{seed}.json", r)
        r = _result("StackCube-v1", "full", [1, 1, 1, 0], [100, 100, 100, 800])
        r["policy"].update(train_seed=seed, demo_hash="sha256:k1", demos=1000, steps=30000, batch_size=32)
        _write(root, f"base_cpu_demos1000/StackCube-v1__full__s{seed}.json", r)

    def dev(name, successes, train_seed=42, **policy):
        r = _result("LiftPegUpright-v1", "full", successes, [200] * len(successes))
        r["policy"].update(train_seed=train_seed, **policy)
        r["config"]["seed"] = 3_000_000
        r["episodes"] = [dict(e, seed=e["seed"] + 2_000_000) for e in r["episodes"]]
        _write(root, f"dev/stage1_LiftPegUpright_s42_e8/{name}.json", r)

    dev("base", [1, 0, 0, 0], demo_hash="sha256:lship")  # made before counts were recorded: 100
    dev("demos300_18k", [1, 1, 0, 0], demo_hash="sha256:l300", demos=300, steps=18000)
    dev("demos300_s43", [1, 1, 1, 1], 43, demo_hash="sha256:l300", steps=18000)  # count unrecorded: from the set
    dev("relative_state", [0, 0, 0, 0], demo_hash="sha256:lship", state_features="relative")  # another recipe
    dev("rec", [1, 1, 1, 1], demo_hash="sha256:lrec", demos=400, recovery_demos=100, steps=18000)
    dev("snapshot", [1, 1, 1, 1], demo_hash="sha256:l300", demos=300, steps=6000,
        checkpoint="runs/dev/x/snapshots/step_0006000")
    text = write_report(ReportConfig(results=root)).read_text()
    curves = json.loads((root / "summary.json").read_text())["demo_curves"]
    test, liftpeg = curves
    assert (test["seeds"], test["task"], test["recipe"]) == ("test", "StackCube-v1", "the paper's recipe")
    assert [(p["demos"], p["samples"], p["train_seeds"]) for p in test["points"]] == [
        (100, 12000 * 32, [42, 43]), (1000, 30000 * 32, [42, 43])]
    assert test["points"][0]["success_mean"] == 0.25 and test["points"][1]["success_mean"] == 0.75
    assert (liftpeg["seeds"], liftpeg["task"]) == ("dev", "LiftPegUpright-v1")
    assert [(p["demos"], p["train_seeds"], p["success_per_seed"]) for p in liftpeg["points"]] == [
        (100, [42], [0.25]), (300, [42, 43], [0.5, 1.0])]
    section = text.split("## Success against the number of demonstrations")[1].split("\n## ")[0]
    assert "| test | SC-VLA (SPI) | the paper's recipe | StackCube | 100: 0.25 [" in section
    assert ("| dev | SC-VLA (SPI) | the paper's recipe | LiftPegUpright | 100: 0.25 (s42; 384k) -> 300: 0.50 / 1.00 "
            "(s42, s43; 576k) |") in section
    assert (root / "figures" / "demo_curves.png").stat().st_size > 0


def test_an_ablation_the_papers_recipe_alone_has_is_not_refused_on_a_recipe_beyond_it(tmp_path):
    """Table 3's ablations run on the paper's recipe only: a 300-demo SPI row without a w/o-ds row is not a stale
    comparison to re-make, while a row under a stale setting (another execution period) still says so."""
    root = tmp_path / "results"
    for folder, extra in (("base_cpu", {}), ("base_cpu_demos300", dict(demos=300))):
        r = _result("LiftPegUpright-v1", "full", [1] * 8 + [0] * 2, [100] * 10)
        r["policy"] |= dict(train_seed=42, demo_hash="sha256:" + folder, **extra)
        _write(root, f"{folder}/LiftPegUpright-v1__full__s42.json", r)
    ablated = _result("LiftPegUpright-v1", "no_ds", [1] * 5 + [0] * 5, [100] * 10)
    ablated["policy"] |= dict(train_seed=42, demo_hash="sha256:base_cpu")
    _write(root, "base_cpu/LiftPegUpright-v1__no_ds__s42.json", ablated)
    write_report(ReportConfig(results=root))
    summary = json.loads((root / "summary.json").read_text())
    assert [c["a"] for c in summary["comparisons"] if c["b"] == "spi/no_ds"] == ["spi/full"]  # the paper's scope
    assert not [x for x in summary["refused"] if "no_ds" in x], summary["refused"]
    stale = dict(ablated, config=dict(ablated["config"], execute=SPI_EXECUTE - 3))  # only under an older period
    _write(root, "base_cpu/LiftPegUpright-v1__no_ds__s42.json", stale)
    write_report(ReportConfig(results=root))
    refused = json.loads((root / "summary.json").read_text())["refused"]
    assert [x for x in refused if "vs spi/no_ds" in x and "(cpu profile)" in x and "re-makes" in x], refused
    assert not [x for x in refused if "vs spi/no_ds" in x and "300 demos" in x], refused


def test_a_base_of_another_size_or_regularisation_is_its_own_row_compared_with_its_twin(tmp_path):
    """A wider DiT, or dropout / weight decay, is another recipe: kept apart from the budget's rows, paired with them."""
    root = tmp_path / "results"
    cpu = DIT_PRESETS["cpu"]
    recipes = {"": ({}, [1] * 4 + [0] * 6),  # older results record neither: the preset at the default
               "_drop": (dict(model=dict(width=cpu.width, depth=cpu.depth, dropout=0.1), weight_decay=0.01), [1] * 8 + [0] * 2),
               "_wide": (dict(model=dict(width=256, depth=cpu.depth, dropout=cpu.dropout)), [1] * 6 + [0] * 4)}
    for seed in (42, 43):
        for suffix, (extra, wins) in recipes.items():
            r = _result("StackCube-v1", "full", wins, [100] * 10)
            r["policy"] |= dict(train_seed=seed, demo_hash="sha256:x", **extra)
            _write(root, f"base_cpu{suffix}/StackCube-v1__full__s{seed}.json", r)
    text = write_report(ReportConfig(results=root)).read_text()
    summary = json.loads((root / "summary.json").read_text())
    rows = {r["scope"]: r["success_mean"] for r in summary["rows"] if r["method"] == "spi"}
    settings = [r["settings"] for r in summary["rows"] if r["method"] == "spi"]
    assert {} in settings and {"regularisation": "dropout 0.1, weight decay 0.01"} in settings  # a row, machine-readable
    assert rows == {"per-task, cpu budget": 0.4,  # three rows, none pooled with another
                    "per-task, cpu budget, dropout 0.1, weight decay 0.01": 0.8,
                    "per-task, cpu budget, DiT 256 x 4 (the budget's: 128 x 4)": 0.6}, rows
    assert "dropout 0.1, weight decay 0.01" in text and "DiT 256 x 4 (the budget's: 128 x 4)" in text
    claims = {c["claim"]: c["diff"] for c in summary["comparisons"]}
    assert claims["dropout 0.1, weight decay 0.01 beats the budget's regularisation (beyond the paper)"] == pytest.approx(0.4)
    assert claims["DiT 256 x 4 beats the budget's model (beyond the paper)"] == pytest.approx(0.2)


def test_dev_curves_say_whether_their_last_snapshot_still_rises(tmp_path):
    """A development curve's row names what its last interval of training bought (the paired difference that
    `scvla curve` records) and reads it: still rising if the interval lies above zero, else plateau."""
    from scvla.eval.report import dev_section

    def curve(name, lo):
        pts = [dict(step=s, samples=s * 32, success=x, ci95=[x - 0.1, x + 0.1]) for s, x in ((8000, 0.2), (16000, 0.4))]
        pts[1]["vs_previous"] = dict(diff=0.2, ci95=[lo, lo + 0.3], p_value=0.01, rising=lo > 0)
        (tmp_path / "dev" / name).mkdir(parents=True)
        (tmp_path / "dev" / name / "curve.json").write_text(json.dumps(dict(run=name, task="StackCube-v1",
                                                                            seeds=[3000000, 3000049], points=pts)))

    curve("a_rising", 0.05)
    curve("b_flat", -0.05)
    rows = [line for line in dev_section(tmp_path) if line.startswith("| a_") or line.startswith("| b_")]
    assert "+0.20 [+0.05, +0.35]: still rising" in rows[0] and "+0.20 [-0.05, +0.25]: plateau (not shown rising)" in rows[1]

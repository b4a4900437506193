"""The report generator rebuilds the tables from stored JSON alone."""

import json

from scvla.eval.report import ReportConfig, write_report

TASKS = ["StackCube-v1", "PlaceSphere-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"]


def _result(task, ablation, successes, lengths):
    n = len(successes)
    ok = [l for s, l in zip(successes, lengths) if s]
    return dict(kind="eval", task=task,
                policy=dict(kind="spi", ablation=ablation, budget="cpu", steps=12000, tasks=[task],
                            train_code=dict(commit="abc1234def")),
                summary=dict(episodes=n, successes=sum(successes), success_rate=sum(successes) / n,
                             success_ci95=[0.1, 0.9], mean_length_success=sum(ok) / len(ok) if ok else None),
                config=dict(seed=1000000, episodes=n), episodes=[])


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
    assert row.count("0.75 [0.10, 0.90] (n=4)") == 4 and row.endswith("| 0.75 |")
    length_rows = [l for l in text.splitlines() if l.startswith("| ours: SC-VLA (SPI)")]
    assert "120 (n=3)" in length_rows[1]
    gr = next(l for l in text.splitlines() if l.startswith("| ours: flow-matching DiT"))
    assert "0.50 [0.10, 0.90] (n=2)" in gr and gr.endswith("| — |")  # three tasks missing: no average
    assert "| paper: SC-VLA (SPI) | 0.96 | 1.00 | 0.82 | 0.50 | 0.82 |" in text
    assert "| full | 0.82 | 0.75 |" in text
    assert "`abc1234def`" in text

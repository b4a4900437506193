"""This machine's demo sets (data/demos/) against another machine's manifests.

Demos are byte-identical for a seed on one machine (tests/test_demos.py); this measures whether they are across
machines: per task, both hashes, seeds in both, equal episode lengths, seeds tried, package versions.
REFERENCE holds `<task>.json` or `<task>/manifest.json`: results/demos/first_machine (the sets the first tables
were trained on) or datasets (the shipped sets).
    PYTHONPATH=src .venv/bin/python scripts/compare_demo_sets.py OUT.json REFERENCE TASK...
"""

import json
import platform
import sys
from pathlib import Path

from scvla.io import write_json_atomic


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def reference_manifest(reference: Path, task: str) -> dict:
    path = reference / f"{task}.json"
    return json.loads((path if path.exists() else reference / task / "manifest.json").read_text())


def main(out: str, reference: str, tasks: list[str]) -> None:
    report = dict(command="python scripts/compare_demo_sets.py " + " ".join([out, reference, *tasks]),
                  cpu_here=cpu_model(), reference=reference, tasks={})
    for t in tasks:
        here = json.loads((Path("data/demos") / t / "manifest.json").read_text())
        rec = reference_manifest(Path(reference), t)
        a = {e["seed"]: e["length"] for e in here["episodes"]}
        b = {e["seed"]: e["length"] for e in rec["episodes"]}
        both = set(a) & set(b)
        report["tasks"][t] = dict(recorded_hash=rec["demo_hash"], here_hash=here["demo_hash"],
                                  same_set=rec["demo_hash"] == here["demo_hash"], seeds_in_both=len(both),
                                  seeds_only_recorded=len(set(b) - set(a)), seeds_only_here=len(set(a) - set(b)),
                                  equal_lengths=sum(a[s] == b[s] for s in both),
                                  seeds_tried=dict(recorded=rec["stats"]["attempts"], here=here["stats"]["attempts"]),
                                  same_versions=rec.get("versions") == here.get("versions"),
                                  versions=here.get("versions"))
        r = report["tasks"][t]
        print(f"{t}: {r['recorded_hash']} -> {r['here_hash']}  {r['seeds_in_both']} seeds in both, "
              f"{r['equal_lengths']} of equal length; seeds tried {r['seeds_tried']}; same versions {r['same_versions']}")
    write_json_atomic(out, report)


if __name__ == "__main__":
    if len(sys.argv) < 4:
        sys.exit("usage: compare_demo_sets.py OUT.json REFERENCE TASK... (REFERENCE: e.g. results/demos/first_machine)")
    main(sys.argv[1], sys.argv[2], sys.argv[3:])

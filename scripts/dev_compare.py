"""Paired comparison of Stage II options against their base on development seeds (scripts/dev_oar.sh studies).

Each option is paired with its study's base.json episode by episode (same base seed, same evaluation seed);
studies of several base seeds of one task are pooled the way `scvla report` pools training seeds:
    PYTHONPATH=src .venv/bin/python scripts/dev_compare.py results/dev/oar_StackCube_b42_e8 [more studies ...]
Prints, per option: success per base seed, option - base with its 95% interval, sign-flip p and verdict, and
the completion-length difference on episodes both succeed in. --json FILE also writes it (atomically).
"""

import json
import sys
from pathlib import Path

from scvla.eval.compare import SeedResult, paired_comparison, paired_length
from scvla.eval.report import same_base_weights
from scvla.io import write_json_atomic


def seed_result(path: Path, seed: int) -> SeedResult:
    eps = json.loads(path.read_text())["episodes"]
    return SeedResult(seed, {e["seed"]: bool(e["success"]) for e in eps}, {e["seed"]: int(e["length"]) for e in eps})


def main(args: list[str]) -> None:
    out = None
    if "--json" in args:
        i = args.index("--json")
        out, args = Path(args[i + 1]), args[:i] + args[i + 2:]
    studies = [Path(a) for a in args]
    base_seed = {s: int(s.name.split("_b")[-1].split("_")[0]) for s in studies}
    def is_eval(p: Path) -> bool:  # a study folder also holds its diagnosis and comparison JSON
        try:
            return json.loads(p.read_text()).get("kind") == "eval"
        except (OSError, ValueError, AttributeError):
            return False

    options = sorted({p.stem for s in studies for p in s.glob("*.json") if is_eval(p)} - {"base"})
    report = []
    for name in options:
        have = [s for s in studies if (s / f"{name}.json").exists()]
        other = [s for s in have if not same_base_weights(*(json.loads((s / f).read_text()) for f in
                                                            (f"{name}.json", "base.json")))]
        for s in other:
            print(f"{name}: {s} refines other base weights than its base.json evaluated: left out")
        have = [s for s in have if s not in other]
        if not have:
            continue
        base = [seed_result(s / "base.json", base_seed[s]) for s in have]
        opt = [seed_result(s / f"{name}.json", base_seed[s]) for s in have]
        cmp_, ln = paired_comparison(opt, base), paired_length(opt, base) or {}
        row = dict(option=name, base_seeds=[base_seed[s] for s in have],
                   base=[round(sum(b.success.values()) / len(b.success), 3) for b in base],
                   option_success=[round(sum(o.success.values()) / len(o.success), 3) for o in opt], **cmp_, **ln)
        report.append(row)
        lo, hi = cmp_["ci95"]
        length = (f"; length {ln['length_diff']:+.1f} [{ln['length_ci95'][0]:+.1f}, {ln['length_ci95'][1]:+.1f}]"
                  f" ({ln['length_pairs']} pairs)") if ln else ""
        print(f"{name:24s} base {row['base']} -> {row['option_success']}: {cmp_['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
              f" p={cmp_['p_value']:.3f} {cmp_['verdict']}{length}")
    if out is not None:
        write_json_atomic(out, dict(studies=[str(s) for s in studies], comparisons=report))


if __name__ == "__main__":
    main(sys.argv[1:])

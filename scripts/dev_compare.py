"""Paired comparison of options against their base on development seeds (scripts/dev_oar.sh Stage II studies,
scripts/dev_stage1.sh Stage I studies).

Each option is paired with its study's base.json episode by episode (same base seed, same evaluation seed);
studies of several base seeds of one task are pooled the way `scvla report` pools training seeds (the report's
own dev section compares within one study):
    PYTHONPATH=src .venv/bin/python scripts/dev_compare.py results/dev/oar_StackCube_b42_e8 [more studies ...]
    PYTHONPATH=src .venv/bin/python scripts/dev_compare.py results/dev/stage1_StackCube_s42_e8 results/dev/stage1_StackCube_s43_e8
Prints, per option: success per base seed, option - base with its 95% interval, sign-flip p and verdict, and
the completion-length difference on episodes both succeed in. --json FILE also writes it (atomically).
--against NAME compares each option with the study's option NAME (e.g. the current default) instead of base.json.
--only NAME compares that option alone (the one a pre-registered rule names).
An option that refined other base weights than its study's base.json evaluated is left out.
"""

import dataclasses
import json
import shlex
import sys
from pathlib import Path

from scvla.eval.compare import paired_comparison, paired_length
from scvla.eval.rows import same_base_weights, seed_result
from scvla.io import write_json_atomic
from scvla.provenance import code_version


def evaluations(study: Path) -> dict[str, dict]:
    """name -> evaluation result of one study folder (it also holds its diagnosis and comparison JSON)."""
    out = {}
    for p in sorted(study.glob("*.json")):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(r, dict) and r.get("kind") == "eval":
            out[p.stem] = r
    return out


def main(args: list[str]) -> None:
    out = None
    if "--json" in args:
        i = args.index("--json")
        out, args = Path(args[i + 1]), args[:i] + args[i + 2:]
    ref = "base"
    if "--against" in args:
        i = args.index("--against")
        ref, args = args[i + 1], args[:i] + args[i + 2:]
    only = None
    if "--only" in args:  # the one comparison a pre-registered rule names
        i = args.index("--only")
        only, args = args[i + 1], args[:i] + args[i + 2:]
    studies = {Path(a): evaluations(Path(a)) for a in args}
    options = sorted({name for files in studies.values() for name in files} - {"base", ref})
    if only is not None:
        if only not in options:
            sys.exit(f"--only {only}: no study holds {only}.json (they hold: {', '.join(options) or 'nothing'})")
        options = [only]
    report = []
    for name in options:
        pairs = []  # (option, base) of each study that has both and pairs them on the same base weights
        for study, files in studies.items():
            if name not in files or ref not in files:
                continue
            if ref != "base" or same_base_weights(files[name], files["base"]):
                pairs.append((files[name], files[ref]))
            else:
                print(f"{name}: {study} refines other base weights than its base.json evaluated: left out")
        if not pairs:
            continue
        # Each study is its own pairing unit (two studies may share a base seed, e.g. on two machines' demo sets):
        # pairs are keyed by study, never matched across studies.
        opt = [dataclasses.replace(seed_result(o), train_seed=k) for k, (o, _) in enumerate(pairs)]
        base = [dataclasses.replace(seed_result(b), train_seed=k) for k, (_, b) in enumerate(pairs)]
        cmp_, ln = paired_comparison(opt, base, min_seeds=1), paired_length(opt, base) or {}
        row = dict(option=name, base_seeds=[seed_result(b).train_seed for _, b in pairs],
                   base=[round(sum(b.success.values()) / len(b.success), 3) for b in base],
                   option_success=[round(sum(o.success.values()) / len(o.success), 3) for o in opt], **cmp_, **ln)
        report.append(row)
        lo, hi = cmp_["ci95"]
        length = (f"; length {ln['length_diff']:+.1f} [{ln['length_ci95'][0]:+.1f}, {ln['length_ci95'][1]:+.1f}]"
                  f" ({ln['length_pairs']} pairs)") if ln else ""
        print(f"{name:24s} {ref} {row['base']} -> {row['option_success']}: {cmp_['diff']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
              f" p={cmp_['p_value']:.3f} {cmp_['verdict']}{length}")
    if out is not None:
        command = shlex.join(["python", "scripts/dev_compare.py", *sys.argv[1:]])
        write_json_atomic(out, dict(studies=[str(s) for s in studies], against=ref, comparisons=report,
                                    command=command, code=code_version()))


if __name__ == "__main__":
    main(sys.argv[1:])

"""Where two policies part ways: each task milestone (and success), paired episode by episode.

`scvla report` pairs success; this pairs every milestone the evaluation recorded (`scvla.envs.milestones`), so a
change that leaves success alone but costs an earlier stage (a residual that breaks the grasp) shows up. Files
are paired in the order given (A1 with B1, ...), by evaluation seed, e.g. OAR on bases s42 / s43 against them:
    PYTHONPATH=src .venv/bin/python scripts/paired_milestones.py \
        --a results/oar_cpu/PegInsertionSide-v1__full__b42.json results/oar_cpu/PegInsertionSide-v1__full__b43.json \
        --b results/base_cpu/PegInsertionSide-v1__full__s42.json results/base_cpu/PegInsertionSide-v1__full__s43.json \
        [--json OUT]
Per milestone: A's and B's rates, the pairs A lost (B reached it, A did not) and won, and the exact two-sided
McNemar p (a binomial test on the discordant pairs). An exploratory reading: no rule was fixed before it.
The pairing and the test are `scvla.eval.compare.paired_milestones` and `mcnemar_exact`; this reads the files.
"""

import json
import shlex
import sys
from pathlib import Path

from scvla.eval.compare import paired_milestones
from scvla.io import write_json_atomic
from scvla.provenance import code_version


def paired(a_files: list[Path], b_files: list[Path]) -> dict:
    """`scvla.eval.compare.paired_milestones` over the result files, A1 with B1, ..."""
    return paired_milestones([(json.loads(fa.read_text()), json.loads(fb.read_text()))
                              for fa, fb in zip(a_files, b_files, strict=True)])


def main(args: list[str]) -> None:
    def take(flag: str) -> list[str]:
        if flag not in args:
            sys.exit(f"paired_milestones: {flag} FILE... is required (see the docstring for an example)")
        i = args.index(flag) + 1
        j = next((k for k in range(i, len(args)) if args[k].startswith("--")), len(args))
        return args[i:j]

    a, b = [Path(p) for p in take("--a")], [Path(p) for p in take("--b")]
    if len(a) != len(b) or not a:
        sys.exit(f"paired_milestones: --a and --b need the same number of files (got {len(a)} and {len(b)})")
    for p in a + b:
        if not p.is_file():
            sys.exit(f"paired_milestones: {p} is not a file; pass scvla eval result JSON")
    res = paired(a, b)
    for name, r in res.items():
        print(f"{name:12s} A {r['a']:.2f}  B {r['b']:.2f}  A lost {r['lost']:3d}  won {r['won']:3d}  "
              f"of {r['pairs']} pairs  McNemar p = {r['p_value']:.2g}")
    if "--json" in args:
        out = Path(args[args.index("--json") + 1])
        write_json_atomic(out, dict(a=[str(p) for p in a], b=[str(p) for p in b], milestones=res,
                                    command=shlex.join(["python", "scripts/paired_milestones.py", *sys.argv[1:]]),
                                    code=code_version()))


if __name__ == "__main__":
    main(sys.argv[1:])

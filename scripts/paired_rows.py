"""Two rows' result files paired by (training seed, evaluation seed), as `scvla report` pairs its comparisons, for
rows the report has no twin rule for (e.g. a recipe chosen on development seeds against an earlier one).

    python scripts/paired_rows.py "results/A/T__full__s*.json" "results/B/T__full__s*.json" [--json OUT]
"""

from __future__ import annotations

import argparse
import glob
import json
import shlex
import sys
from pathlib import Path

from scvla.eval.compare import paired_comparison, paired_length
from scvla.eval.rows import seed_result
from scvla.io import write_json_atomic
from scvla.provenance import code_version


def main(args: list[str]) -> None:
    parser = argparse.ArgumentParser(description="Two rows paired by (training seed, evaluation seed): A - B.")
    parser.add_argument("glob_a", help="row A's result files, e.g. 'results/A/T__full__s*.json'")
    parser.add_argument("glob_b", help="row B's result files")
    parser.add_argument("--json", type=Path, help="also write the comparison here (atomically)")
    ns = parser.parse_args(args)
    out, globs = ns.json, [ns.glob_a, ns.glob_b]
    files = [sorted(glob.glob(g)) for g in globs]
    for g, f in zip(globs, files):
        if not f:
            sys.exit(f"{g}: no result file matches")
    a, b = ([seed_result(json.loads(Path(p).read_text())) for p in f] for f in files)
    c, length = paired_comparison(a, b), paired_length(a, b)
    if c is None:
        sys.exit("nothing pairs: the two rows share no (training seed, evaluation seed)")
    print(f"A - B = {c['diff']:+.3f} [{c['ci95'][0]:+.3f}, {c['ci95'][1]:+.3f}] p={c['p_value']:.3f} "
          f"{c['verdict']} ({c['seeds']} seeds, {c['pairs']} pairs)")
    if out is not None:
        write_json_atomic(out, dict(a=files[0], b=files[1], comparison=c, length=length, code=code_version(),
                                    command="python " + " ".join(shlex.quote(x) for x in sys.argv)))


if __name__ == "__main__":
    main(sys.argv[1:])

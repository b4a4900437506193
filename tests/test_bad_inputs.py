"""Every bad input gets one clear line: a table of bad command lines, each run through `scvla.cli.main`.

Each case asserts: a non-zero exit; on stderr exactly one line, starting with `scvla: error:` and
holding the case's expected words; no traceback; and nothing changed on disk (every file and folder
of the test's workspace, inputs, outputs and the working directory, is hashed before and after:
no input touched, no output created).

tyro's own usage errors (a value that does not parse as the option's type, a choice outside a
`Literal`, a missing required option) are printed by tyro as a framed message of several lines that
names the option and its help. Those are accepted as they are, rather than re-wrapping tyro's
parser: such cases are marked `usage=True` and must exit 2, without a traceback, naming the option.

Adding a case (e.g. for `scvla serve`): append a `Case` to CASES. In its arguments `{in}` is the
workspace's input folder (see `ws` for what it holds: demos, checkpoints good and broken, a file,
a folder), `{out}` an empty output folder, `{ro}` a folder nobody may write into.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from dataclasses import dataclass
from pathlib import Path

import pytest

from scvla.checkpoint import META, WEIGHTS
from scvla.cli import main
from scvla.models.policy_config import PolicyConfig
from scvla.train.base import TrainBaseConfig, train_base

pytestmark = pytest.mark.sim

TASK = "PlaceSphere-v1"
LONG = "n" * 300  # longer than any file system's name limit (255)


@dataclass(frozen=True)
class Case:
    argv: str
    """The command line after `scvla`, split on spaces; {in}, {out}, {ro} are replaced (see the module doc)."""
    expect: str
    """Words the error line must contain (for usage errors: the option tyro names)."""
    usage: bool = False
    """A tyro usage error (several framed lines) rather than one `scvla: error:` line."""
    pending: str | None = None
    """Why the case does not pass yet (it is skipped, not run: it would start real work)."""


BASE = "{in}/base/checkpoint"
TB = f"train-base --task {TASK} --data-root {{in}}/demos --budget tiny --policy.dit-preset tiny --out {{out}}/tb"
TR = f"train-residual --base {BASE} --task {TASK} --budget tiny --out {{out}}/tr"
EV = f"eval --task {TASK} --out {{out}}/e.json --checkpoint"
PL = f"pipeline --task {TASK} --out {{out}}/pl"
DEMO = f"{{in}}/demos/{TASK}"

CASES: dict[str, Case] = {
    # demos (the CLI-level cases; demos.py's own are the lead's)
    "demos-num-0": Case(f"demos --task {TASK} --num 0 --out {{out}}/d", "--num 0"),
    "demos-num-negative": Case(f"demos --task {TASK} --num -3 --out {{out}}/d", "--num -3"),
    "demos-unknown-task": Case("demos --task Nope-v1 --num 1 --out {out}/d", "unknown task 'Nope-v1'"),
    "demos-num-not-int": Case("demos --num many --out {out}/d", "--num", usage=True),
    "demos-obs-choice": Case("demos --obs depth --out {out}/d", "--obs", usage=True),
    "demos-workers-0": Case(f"demos --task {TASK} --num 1 --workers 0 --out {{out}}/d", "--workers 0"),
    "demos-camera-size-8": Case(f"demos --task {TASK} --num 1 --camera-size 8 --out {{out}}/d", "--camera-size 8"),
    "demos-max-attempts-0": Case(f"demos --task {TASK} --num 1 --max-attempts 0 --out {{out}}/d", "--max-attempts 0"),
    "demos-seed-start-negative": Case(f"demos --task {TASK} --num 1 --seed-start -1 --out {{out}}/d", "--seed-start -1"),
    "demos-out-is-file": Case(f"demos --task {TASK} --num 1 --out {{in}}/afile", "is a file, not a folder"),
    "demos-recover-without-base": Case(f"demos --task {TASK} --num 1 --recover-from {{in}}/nothing --out {{out}}/d",
                                       "go together"),
    "demos-recover-no-checkpoint": Case(f"demos --task {TASK} --num 1 --recover-from {{in}}/nothing "
                                        f"--recover-base {{in}}/nothing --seed-start 5 --out {{out}}/d",
                                        "no such checkpoint folder"),
    "demos-out-under-file": Case(f"demos --task {TASK} --num 1 --out {{in}}/afile/d", "Not a directory"),
    # train-base: options
    "train-base-steps-0": Case(f"{TB} --steps 0", "--steps 0: must be >= 1"),
    "train-base-steps-negative": Case(f"{TB} --steps -5", "--steps -5: must be >= 1"),
    "train-base-steps-not-int": Case(f"{TB} --steps abc", "--steps", usage=True),
    "train-base-batch-size-0": Case(f"{TB} --batch-size 0", "--batch-size 0"),
    "train-base-num-threads-negative": Case(f"{TB} --num-threads -1", "--num-threads -1"),
    "train-base-val-fraction-1": Case(f"{TB} --val-fraction 1.0", "--val-fraction 1.0: must be in [0.0, 1.0)"),
    "train-base-val-fraction-negative": Case(f"{TB} --val-fraction -0.1", "--val-fraction -0.1"),
    "train-base-lr-0": Case(f"{TB} --lr 0", "--lr 0.0"),
    "train-base-lr-nan": Case(f"{TB} --lr nan", "--lr nan"),
    "train-base-warmup-frac": Case(f"{TB} --warmup-frac 1.5", "--warmup-frac 1.5"),
    "train-base-val-frames-0": Case(f"{TB} --val-frames 0", "--val-frames 0"),
    "train-base-seed-negative": Case(f"{TB} --seed -1", "--seed -1"),
    "train-base-snapshot-every-0": Case(f"{TB} --snapshot-every 0", "--snapshot-every 0"),
    "train-base-unknown-task": Case(f"{TB} --task Nope-v1", "unknown task 'Nope-v1'"),
    "train-base-budget-choice": Case(f"{TB} --budget huge", "--budget", usage=True),
    "train-base-policy-depth-0": Case(f"{TB} --policy.depth 0", "--policy.depth 0"),
    "train-base-policy-width-odd": Case(f"{TB} --policy.width 33", "--policy.width 33"),
    "train-base-policy-dropout-1": Case(f"{TB} --policy.dropout 1", "--policy.dropout 1.0"),
    "train-base-policy-preset": Case(f"{TB} --policy.dit-preset huge", "--policy.dit-preset 'huge' is unknown"),
    "train-base-action-horizon-0": Case(f"{TB} --data.action-horizon 0", "--data.action-horizon 0"),
    # train-base: data and paths
    "train-base-task-vs-manifest": Case(f"{TB} --data-root {{in}}/mislabeled",
                                        "holds StackCube-v1 demonstrations, not PlaceSphere-v1"),
    "train-base-rgb-on-state-demos": Case(f"{TB} --policy.obs-encoders rgb", "obs mode 'state'"),
    "train-base-no-demos": Case(f"{TB} --data-root {{in}}/nothing", "does not exist"),
    "train-base-all-held-out": Case(f"{TB} --val-fraction 0.9", "holds out every episode"),
    "train-base-other-run": Case(f"{TB.replace('{out}/tb', '{in}/base')} --steps 3", "holds a run with another config"),
    "train-base-out-is-file": Case(f"{TB} --out {{in}}/afile", "is a file, not a folder"),
    "train-base-out-under-file": Case(f"{TB} --out {{in}}/afile/run", "afile is a file, not a folder"),
    "train-base-out-too-long": Case(f"{TB} --out {{out}}/{LONG}", "300 bytes long"),
    "train-base-out-read-only": Case(f"{TB} --out {{ro}}/run", "cannot create it in"),
    # train-residual
    "train-residual-num-envs-0": Case(f"{TR} --num-envs 0", "--num-envs 0"),
    "train-residual-execute-17": Case(f"{TR} --execute 17", "--execute 17: must be in [1, 16]"),
    "train-residual-total-steps-0": Case(f"{TR} --total-steps 0", "--total-steps must be a positive int"),
    "train-residual-learning-starts": Case(f"{TR} --learning-starts 8", "--learning-starts must be >= batch_size"),
    "train-residual-exploration": Case(f"{TR} --exploration-steps 100000", "--exploration-steps must be <="),
    "train-residual-eval-episodes-0": Case(f"{TR} --eval-episodes 0", "--eval-episodes 0"),
    "train-residual-max-episode-steps-0": Case(f"{TR} --max-episode-steps 0", "--max-episode-steps 0"),
    "train-residual-num-threads-negative": Case(f"{TR} --num-threads -1", "--num-threads -1"),
    "train-residual-w-guide-negative": Case(f"{TR} --w-guide -1", "--w-guide must be finite and >= 0"),
    "train-residual-scale-nan": Case(f"{TR} --residual-scale-train nan",
                                     "--residual-scale-train nan: must be a finite number >= 0"),
    "train-residual-scale-eval-negative": Case(f"{TR} --residual-scale-eval -0.1",
                                               "--residual-scale-eval -0.1: must be a finite number >= 0"),
    "train-residual-scale-rule-choice": Case(f"{TR} --residual-scale-rule half", "--residual-scale-rule", usage=True),
    "train-residual-seed-negative": Case(f"{TR} --seed -1", "--seed -1"),
    "train-residual-eta-typo": Case(f"{TR} --eta constnat", "Did you mean 'constant'"),
    "train-residual-r-env-choice": Case(f"{TR} --r-env dense", "--r-env", usage=True),
    "train-residual-unknown-task": Case(f"{TR} --task Nope-v1", "Nope-v1"),
    "train-residual-base-missing": Case(f"{TR} --base {{in}}/nothing", "no checkpoint at"),
    "train-residual-base-is-demos": Case(f"{TR} --base {DEMO}", "config.json missing"),
    "train-residual-base-other-task": Case(f"{TR} --task StackCube-v1", "was trained on ['PlaceSphere-v1']"),
    "train-residual-base-meta-list": Case(f"{TR} --base {{in}}/ckpt_list", "holds a JSON list, not an object"),
    "train-residual-base-arch": Case(f"{TR} --base {{in}}/ckpt_width", "does not match"),
    "train-residual-out-is-file": Case(f"{TR} --out {{in}}/afile", "is a file, not a folder"),
    # eval
    "eval-episodes-0": Case(f"{EV} {BASE} --episodes 0", "--episodes 0: must be >= 1"),
    "eval-execute-0": Case(f"{EV} {BASE} --execute 0", "--execute 0"),
    "eval-max-episode-steps-0": Case(f"{EV} {BASE} --max-episode-steps 0", "--max-episode-steps 0"),
    "eval-workers-0": Case(f"{EV} {BASE} --workers 0", "--workers 0"),
    "eval-seed-negative": Case(f"{EV} {BASE} --seed -1", "--seed -1"),
    "eval-gripper-unknown": Case(f"{EV} {BASE} --gripper half", "--gripper 'half'"),
    "eval-residual-scale-negative": Case(f"{EV} {BASE} --residual-scale -0.1",
                                         "--residual-scale -0.1: must be a finite number >= 0"),
    "eval-residual-scale-on-a-base": Case(f"{EV} {BASE} --residual-scale 0.01", "applies to base + residual"),
    "eval-flow-noise-negative": Case(f"{EV} {BASE} --flow-noise -1", "--flow-noise must be a finite number >= 0"),
    "eval-flow-noise-remote": Case(f"eval --task PlaceSphere-v1 --out {{out}}/e.json --remote ws://127.0.0.1:9 "
                                   "--flow-noise 0.5", "--flow-noise is set where the policy runs"),
    "eval-residual-direction-unknown": Case(f"{EV} {BASE} --residual-direction sideways",
                                            "--residual-direction 'sideways'"),
    "eval-residual-direction-on-a-base": Case(f"{EV} {BASE} --residual-direction reversed",
                                              "--residual-direction applies to base + residual checkpoints"),
    "eval-residual-direction-remote": Case(f"eval --task PlaceSphere-v1 --out {{out}}/e.json --remote ws://127.0.0.1:9 "
                                           "--residual-direction reversed", "--residual-direction is set where"),
    "eval-episodes-not-int": Case(f"{EV} {BASE} --episodes ten", "--episodes", usage=True),
    "eval-obs-unknown": Case(f"{EV} {BASE} --obs depth", "--obs 'depth'"),
    "eval-obs-mismatch": Case(f"{EV} {BASE} --obs rgb", "trained with obs mode 'state'"),
    "eval-other-task": Case(f"eval --task StackCube-v1 --out {{out}}/e.json --checkpoint {BASE}", "was trained on"),
    "eval-unknown-task": Case(f"eval --task Nope-v1 --out {{out}}/e.json --checkpoint {BASE}", "unknown task"),
    "eval-no-checkpoint": Case(f"{EV} {{in}}/nothing", "no checkpoint at"),
    "eval-meta-list": Case(f"{EV} {{in}}/ckpt_list", "holds a JSON list, not an object"),
    "eval-meta-corrupt": Case(f"{EV} {{in}}/ckpt_badjson", "config.json is corrupt"),
    "eval-meta-no-policy": Case(f"{EV} {{in}}/ckpt_nopolicy", "has no 'policy' entry"),
    "eval-meta-policy-list": Case(f"{EV} {{in}}/ckpt_policylist", "'policy' is a list, not a dict"),
    "eval-meta-policy-unknown-key": Case(f"{EV} {{in}}/ckpt_policykey", "'policy' does not describe an SPI policy"),
    "eval-meta-normalizer": Case(f"{EV} {{in}}/ckpt_normalizer", "'normalizer' is incomplete"),
    "eval-meta-kind": Case(f"{EV} {{in}}/ckpt_kind", "is a 'weird' checkpoint"),
    "eval-meta-residual-no-sac": Case(f"{EV} {{in}}/ckpt_nosac", "has no 'sac' entry"),
    "eval-arch-width": Case(f"{EV} {{in}}/ckpt_width", "mis-shaped"),
    "eval-arch-depth": Case(f"{EV} {{in}}/ckpt_depth", "missing 18"),
    "eval-arch-ablation": Case(f"{EV} {{in}}/ckpt_ablation", "unexpected"),
    "eval-weights-corrupt": Case(f"{EV} {{in}}/ckpt_badweights", "missing or corrupt"),
    "eval-out-is-folder": Case(f"eval --task {TASK} --checkpoint {BASE} --out {{in}}/adir", "is a folder, not a file"),
    "eval-out-under-file": Case(f"eval --task {TASK} --checkpoint {BASE} --out {{in}}/afile/e.json",
                                "afile is a file, not a folder"),
    "eval-out-read-only": Case(f"eval --task {TASK} --checkpoint {BASE} --out {{ro}}/e.json", "cannot create it in"),
    "eval-out-too-long": Case(f"eval --task {TASK} --checkpoint {BASE} --out {{out}}/{LONG}.json", "bytes long"),
    # serve (the same --residual-scale as eval)
    "serve-residual-scale-negative": Case(f"serve --checkpoint {BASE} --residual-scale -1",
                                          "--residual-scale -1.0: must be a finite number >= 0"),
    # curve
    "curve-no-run": Case("curve --run {in}/nothing --out {out}/c", "does not exist"),
    "curve-no-snapshots": Case("curve --run {in}/base --out {out}/c", "has no snapshots/"),
    "curve-execute-0": Case("curve --run {in}/base --execute 0 --out {out}/c", "--execute 0"),
    "curve-every-0": Case("curve --run {in}/base --every 0 --out {out}/c", "--every 0"),
    "curve-test-seeds": Case("curve --run {in}/base --seed 1000000 --out {out}/c", "development seeds"),
    # open-loop
    "open-loop-episodes-0": Case(f"open-loop --checkpoint {BASE} --task {TASK} --episodes 0 --out {{out}}/o.json",
                                 "--episodes 0"),
    "open-loop-wrong-task": Case(f"open-loop --checkpoint {BASE} --task StackCube-v1 --out {{out}}/o.json",
                                 "was trained on"),
    "open-loop-mislabeled-demos": Case(f"open-loop --checkpoint {BASE} --task {TASK} --demos {{in}}/mislabeled/{TASK} "
                                       "--out {out}/o.json", "holds StackCube-v1 demonstrations"),
    "open-loop-too-many": Case(f"open-loop --checkpoint {BASE} --task {TASK} --demos {DEMO} --episodes 99 "
                               "--out {out}/o.json", "--episodes 2 or fewer"),
    # pipeline
    "pipeline-demos-0": Case(f"{PL} --demos 0", "--demos 0"),
    "pipeline-demo-workers-0": Case(f"{PL} --demo-workers 0", "--demo-workers 0"),
    "pipeline-base-steps-0": Case(f"{PL} --base-steps 0", "--base-steps 0"),
    "pipeline-rl-steps-0": Case(f"{PL} --rl-steps 0", "--rl-steps 0"),
    "pipeline-eval-episodes-0": Case(f"{PL} --eval-episodes 0", "--eval-episodes 0"),
    "pipeline-max-episode-steps-0": Case(f"{PL} --max-episode-steps 0", "--max-episode-steps 0"),
    "pipeline-learning-starts": Case(f"{PL} --rl-learning-starts 10", "--rl-learning-starts must be >= batch_size"),
    "pipeline-exploration": Case(f"{PL} --rl-exploration-steps 20000", "--rl-exploration-steps must be <="),
    "pipeline-two-tasks": Case("pipeline --task StackCube-v1,PlaceSphere-v1 --out {out}/pl", "runs one task"),
    "pipeline-unknown-task": Case("pipeline --task Nope-v1 --out {out}/pl", "unknown task"),
    "pipeline-out-is-file": Case("pipeline --out {in}/afile", "is a file, not a folder"),
    # report
    "report-no-results": Case("report --results {in}/nothing", "no such results folder"),
    "report-results-is-file": Case("report --results {in}/afile", "is a file, not a results folder"),
    "report-out-is-folder": Case("report --results {in}/results --out {in}/adir", "is a folder, not a file"),
    "report-out-read-only": Case("report --results {in}/results --out {ro}/README.md", "cannot create it in"),
    # export-lerobot (fails before the LeRobot venv is needed)
    "export-no-data": Case("export-lerobot --out {out}/x", "--data", usage=True),
    "export-data-missing": Case("export-lerobot --data {in}/nothing --out {out}/x", "no such demo folder"),
    "export-data-is-file": Case("export-lerobot --data {in}/afile --out {out}/x", "is a file, not a demo folder"),
    "export-data-twice": Case(f"export-lerobot --data {DEMO} {DEMO} --out {{out}}/x", "is given twice"),
    "export-data-not-demos": Case("export-lerobot --data {in}/adir --out {out}/x", "manifest.json is missing"),
    "export-out-exists": Case(f"export-lerobot --data {DEMO} --out {{in}}/adir", "already exists"),
    "export-out-is-file": Case(f"export-lerobot --data {DEMO} --out {{in}}/afile", "is a file, not a folder"),
    # reproduce, train-lerobot, bench
    "reproduce-jobs-0": Case("reproduce --jobs 0 --dry-run", "--jobs 0"),
    "reproduce-unknown-task": Case("reproduce --tasks Nope-v1 --dry-run", "unknown task"),
    "train-lerobot-steps-0": Case("train-lerobot --steps 0 --out {out}/lr", "--steps 0"),
    "train-lerobot-save-every-0": Case("train-lerobot --save-every 0 --out {out}/lr", "--save-every 0"),
    "train-lerobot-batch-size-0": Case("train-lerobot --batch-size 0 --out {out}/lr", "--batch-size 0"),
    "train-lerobot-policy-choice": Case("train-lerobot --policy pi0 --out {out}/lr", "--policy", usage=True),
    "train-lerobot-task-vs-manifest": Case(f"train-lerobot --task {TASK} --data-root {{in}}/mislabeled "
                                           "--export-root {out}/ex --out {out}/lr", "holds StackCube-v1 demonstrations"),
    "bench-env-steps-0": Case("bench env --env.steps 0", "--env.steps 0"),
    "bench-latency-iters-0": Case("bench latency --model.iters 0", "--model.iters 0"),
    "bench-rl-workers-0": Case("bench rl --rl.workers 0", "--rl.workers '0'"),
}


def _snapshot(root: Path) -> dict[str, tuple]:
    """Every path under `root`: files with their content hash, modification time and mode; folders with
    their mode (not their modification time: the output-path check tries to create an empty file there,
    removed at once, to see that writing works)."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        if stat.S_ISREG(st.st_mode):
            out[str(p.relative_to(root))] = (hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mtime_ns,
                                             stat.S_IMODE(st.st_mode))
        else:
            out[str(p.relative_to(root))] = ("dir", stat.S_IMODE(st.st_mode))
    return out


def _edited_copy(src: Path, dst: Path, edit) -> None:
    shutil.copytree(src, dst)
    meta = json.loads((dst / META).read_text())
    (dst / META).write_text(json.dumps(edit(meta)))


def _read_only_dir(root: Path) -> Path | None:
    """A folder no file can be created in: chmod 555, or (as root, whom permissions do not stop) /sys."""
    from scvla.checks import _not_writable

    ro = root / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    if _not_writable(ro):
        return ro
    ro.chmod(0o755)
    ro.rmdir()
    for system in (Path("/sys"), Path("/proc")):
        if system.is_dir() and _not_writable(system):
            return system / "scvla-read-only-test"
    return None


@pytest.fixture(scope="module")
def ws(place_sphere_demos, tmp_path_factory):
    """The workspace: in/ (demos, a tiny base checkpoint and broken copies of it, a file, a folder), out/, cwd/."""
    from scvla.envs.tasks import supported_tasks

    supported_tasks()  # import ManiSkill's planners (and their log output) outside the captured cases
    root = tmp_path_factory.mktemp("bad_inputs")
    inp = root / "in"
    demos = inp / "demos" / TASK
    shutil.copytree(place_sphere_demos, demos)
    base = train_base(TrainBaseConfig(task=TASK, data_root=inp / "demos", out=inp / "base", budget="tiny", steps=2,
                                      progress=False, policy=PolicyConfig(dit_preset="tiny")))
    shutil.copytree(demos, inp / "mislabeled" / TASK)
    manifest = inp / "mislabeled" / TASK / "manifest.json"
    manifest.write_text(json.dumps(dict(json.loads(manifest.read_text()), task="StackCube-v1")))

    def policy(**kw):
        return lambda m: dict(m, policy=dict(m["policy"], **kw))

    _edited_copy(base, inp / "ckpt_list", lambda m: [m])
    _edited_copy(base, inp / "ckpt_nopolicy", lambda m: {k: v for k, v in m.items() if k != "policy"})
    _edited_copy(base, inp / "ckpt_policylist", lambda m: dict(m, policy=list(m["policy"].values())))
    _edited_copy(base, inp / "ckpt_policykey", policy(heads=8))
    _edited_copy(base, inp / "ckpt_normalizer", lambda m: dict(m, normalizer={"tasks": [TASK]}))
    _edited_copy(base, inp / "ckpt_kind", lambda m: dict(m, kind="weird"))
    _edited_copy(base, inp / "ckpt_nosac", lambda m: dict(m, kind="sac_residual", task=TASK, base_checkpoint=str(base),
                                                          execute=5))
    _edited_copy(base, inp / "ckpt_width", policy(width=64))
    _edited_copy(base, inp / "ckpt_depth", policy(depth=4))
    _edited_copy(base, inp / "ckpt_ablation", policy(ablation="no_both"))
    shutil.copytree(base, inp / "ckpt_badjson")
    (inp / "ckpt_badjson" / META).write_text('{"kind": "spi_base", ')
    shutil.copytree(base, inp / "ckpt_badweights")
    (inp / "ckpt_badweights" / WEIGHTS).write_bytes(b"\x08" + bytes(20))
    (inp / "afile").write_text("a file, not a folder\n")
    (inp / "adir").mkdir()
    (inp / "results").mkdir()
    for name in ("out", "cwd"):
        (root / name).mkdir()
    ro = _read_only_dir(inp)
    yield dict(root=root, subst={"in": str(inp), "out": str(root / "out"), "ro": str(ro) if ro else None})
    if ro is not None and ro.parent == inp:
        ro.chmod(0o755)


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_one_clear_line(name, ws, capsys, monkeypatch):
    case = CASES[name]
    if case.pending:
        pytest.skip(case.pending)
    if "{ro}" in case.argv and ws["subst"]["ro"] is None:
        pytest.skip("no folder here refuses writes")
    argv = [a.format(**ws["subst"]) for a in case.argv.split()]
    monkeypatch.chdir(ws["root"] / "cwd")  # a default output path lands here, where it is seen
    before = _snapshot(ws["root"])
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as e:  # tyro's usage errors
        code = e.code
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    if case.usage:
        assert code == 2 and case.expect in err, (code, err)
    else:
        assert code != 0, (code, err)
        assert len(lines) == 1 and lines[0].startswith("scvla: error: "), err
        assert case.expect in lines[0], lines[0]
    assert _snapshot(ws["root"]) == before, "a file or folder was created or changed"


def test_table_covers_every_command():
    commands = {c.argv.split()[0] for c in CASES.values()}
    assert {"demos", "train-base", "train-residual", "eval", "pipeline", "report", "export-lerobot",
            "open-loop"} <= commands
    assert sum(c.pending is None for c in CASES.values()) >= 40

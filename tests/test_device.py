"""`--device auto|cpu|cuda`: the one resolver, the four commands that take it, CPU checkpoints, resume on the same
kind of device. No GPU here: CUDA's presence is faked where a branch needs it (nothing is moved to a GPU)."""

from collections import OrderedDict
from pathlib import Path

import pytest
import torch
import tyro

from scvla.checkpoint import cpu_tensors
from scvla.cli import Commands, main
from scvla.errors import ScvlaError
from scvla.runtime import check_resume_device, resolve_device

pytestmark = pytest.mark.unit
CPU = torch.device("cpu")


def _no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_auto_is_cuda_only_where_torch_sees_one(monkeypatch):
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")  # this machine
    _no_cuda(monkeypatch)
    assert resolve_device("auto") == CPU and resolve_device("cpu") == CPU
    with pytest.raises(ScvlaError) as e:
        resolve_device("cuda")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("--device cuda: no CUDA device is visible") and "--device cpu" in msg
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda") == resolve_device("cuda")  # no tensor made: no GPU needed
    assert resolve_device("cpu") == CPU  # an explicit cpu stays the CPU on a GPU machine
    with pytest.raises(ScvlaError, match="use auto, cpu or cuda"):
        resolve_device("tpu")


def _argv(tmp_path: Path) -> dict[str, list[str]]:
    ckpt = str(tmp_path / "ckpt")  # never read: these only parse, or stop at the device
    return {"train-base": ["train-base", "--out", str(tmp_path / "tb")],
            "train-residual": ["train-residual", "--base", ckpt, "--out", str(tmp_path / "tr")],
            "eval": ["eval", "--checkpoint", ckpt, "--out", str(tmp_path / "e.json")],
            "serve": ["serve", "--checkpoint", ckpt]}


def test_the_four_commands_take_device_auto_by_default(tmp_path):
    for name, argv in _argv(tmp_path).items():
        assert tyro.cli(Commands, args=argv).device == "auto", name
        assert tyro.cli(Commands, args=[*argv, "--device", "cpu"]).device == "cpu", name
        with pytest.raises(SystemExit):  # a choice outside the Literal: tyro's usage error
            tyro.cli(Commands, args=[*argv, "--device", "tpu"])


def test_cuda_without_a_gpu_is_one_line_before_any_work(monkeypatch, tmp_path, capsys):
    _no_cuda(monkeypatch)
    for name, argv in _argv(tmp_path).items():
        assert main([*argv, "--device", "cuda"]) == 2, name
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "scvla: error: --device cuda: no CUDA device is visible" in err, (name, err)
    assert not (tmp_path / "ckpt").exists() and not (tmp_path / "e.json").exists()


def test_a_run_resumes_on_the_kind_of_device_it_started_on():
    check_resume_device(Path("run"), None, CPU)  # recorded before --device: a CPU run
    check_resume_device(Path("run"), "cpu", CPU)
    with pytest.raises(ScvlaError, match="run was trained on cuda, not cpu: resume it with --device cuda"):
        check_resume_device(Path("run"), "cuda", CPU)
    with pytest.raises(ScvlaError, match="trained on cpu, not cuda"):
        check_resume_device(Path("run"), None, torch.device("cuda"))


def test_the_device_flag_is_not_a_runs_identity():
    import json

    from scvla.checkpoint import dataclass_dict
    from scvla.train.base import TrainBaseConfig, _comparable
    from scvla.train.residual import NOT_IDENTITY

    def record(**kw):
        return dict(cfg=json.loads(json.dumps(dataclass_dict(TrainBaseConfig(**kw)), default=str)), budget={},
                    tasks=["PlaceSphere-v1"])

    # auto and cpu are the same run on a CPU (the device that ran is checked on its own: check_resume_device)
    assert _comparable(record(device="cpu")) == _comparable(record()) == _comparable(record(device="cuda"))
    assert "device" in NOT_IDENTITY


def test_a_train_state_on_the_cpu_is_saved_as_it_is():
    t = torch.arange(3.0)
    sd = OrderedDict(w=t)
    sd._metadata = {"": {"version": 1}}  # what Module.state_dict() carries for load_state_dict
    tree = dict(step=3, raw_weights=sd, opt={"state": {0: {"exp_avg": t}}, "param_groups": [{"betas": (0.9, 0.99)}]},
                generators=[dict(torch=torch.get_rng_state())])
    out = cpu_tensors(tree)
    assert out["step"] == 3 and out["raw_weights"]["w"] is t  # the very tensors: the same bytes on disk
    assert out["generators"][0]["torch"] is tree["generators"][0]["torch"]
    assert type(out["raw_weights"]) is OrderedDict and out["raw_weights"]._metadata == sd._metadata
    assert out["opt"]["state"][0]["exp_avg"] is t and out["opt"]["param_groups"][0]["betas"] == (0.9, 0.99)

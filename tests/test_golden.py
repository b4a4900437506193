"""Golden outputs: the DiT's loss and one flow-matching sample, and one SAC update, against tensors on disk.

A change that moves any of these numbers fails here, so a refactor is checked to change no number.
Regenerate (only when the change of numbers is intended): `.venv/bin/python -m tests.golden.make_golden`.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tests.golden.make_golden import CASES

pytestmark = pytest.mark.unit
HERE = Path(__file__).parent / "golden"


@pytest.mark.parametrize("name", sorted(CASES))
def test_matches_the_stored_tensors(name):
    torch.set_num_threads(1)
    stored = load_file(str(HERE / f"{name}.safetensors"))
    fresh = {k: v.detach() for k, v in CASES[name]().items()}
    assert sorted(fresh) == sorted(stored)
    for k, v in stored.items():
        torch.testing.assert_close(fresh[k], v, rtol=1e-5, atol=1e-6, msg=lambda m: f"{name}: {k}: {m}")

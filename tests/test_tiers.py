"""Every test file declares its tier (unit / sim / e2e), so `pytest -m unit` is the fast loop."""

from pathlib import Path

import pytest

pytestmark = pytest.mark.unit


def test_every_test_file_has_one_tier():
    for path in sorted(Path(__file__).parent.glob("test_*.py")):
        text = path.read_text()
        tiers = [t for t in ("unit", "sim", "e2e") if f"pytest.mark.{t}" in text.split("def ", 1)[0]]
        assert len(tiers) == 1, f"{path.name}: tiers {tiers} (declare exactly one pytestmark tier)"

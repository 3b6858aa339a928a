"""The data in ../shared/ beside the checkout (real clips, the FlyingChairs samples): a test
that needs it skips on a clone without it, and fails when CLEARFIELD_REQUIRE_SAMPLES is set
(CI sets it: there, a missing sample is a broken set-up, not a reason to test less)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def missing(what: str) -> None:
    """Skip (or, with CLEARFIELD_REQUIRE_SAMPLES, fail) because `what` is not there."""
    if os.environ.get("CLEARFIELD_REQUIRE_SAMPLES"):
        pytest.fail(f"{what} (CLEARFIELD_REQUIRE_SAMPLES is set)")
    pytest.skip(what)

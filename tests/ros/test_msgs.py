"""crtk_msgs as genpy generates them match the dVRK's own: their md5sums are those of
../shared/CRTK.md, as are the standard messages ClearField uses."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.ros.conftest import _ros_or_skip

CRTK_MD = Path(__file__).resolve().parents[2].parent / "shared" / "CRTK.md"


def documented_sums() -> dict[str, str]:
    text = CRTK_MD.read_text()
    return dict(re.findall(r"`(\w+_msgs/\w+)`[^`]*?md5sum `([0-9a-f]{32})`", text))


def test_the_contract_lists_the_sums():
    sums = documented_sums()
    assert {"crtk_msgs/StringStamped", "crtk_msgs/OperatingState",
            "geometry_msgs/PoseStamped", "sensor_msgs/JointState"} <= set(sums)


@pytest.mark.parametrize("name", ["crtk_msgs/StringStamped", "crtk_msgs/OperatingState",
                                  "geometry_msgs/PoseStamped", "sensor_msgs/JointState"])
def test_md5sums_match_the_dvrk(name, tmp_path):
    _ros_or_skip()
    package, message = name.split("/")
    if package == "crtk_msgs":
        from app.ros.msgs import crtk_msgs, generate

        kind = getattr(crtk_msgs(), message)
        # A fresh generation (not only the cached one) gives the same.
        import importlib.util
        root = generate(tmp_path / "generated")
        path = root / "crtk_msgs" / "msg" / f"_{message}.py"
        spec = importlib.util.spec_from_file_location(f"fresh_{message}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        assert getattr(module, message)._md5sum == kind._md5sum
    else:
        import importlib
        kind = getattr(importlib.import_module(f"{package}.msg"), message)
    assert kind._md5sum == documented_sums()[name]

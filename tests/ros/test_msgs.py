"""crtk_msgs as genpy generates them match the dVRK's own, and so do the standard messages
ClearField uses: ROS 1 matches a topic's type by these md5sums."""

from __future__ import annotations

import re

import pytest

from tests.ros.conftest import _ros_or_skip
from tests.samples import SHARED, missing

# The dVRK's md5sums: crtk_msgs' from the message definitions of
# collaborative-robotics/crtk_msgs (msg/StringStamped.msg, msg/OperatingState.msg) as genpy
# sums them, the standard ones from ROS Noetic's geometry_msgs and sensor_msgs; the same
# figures are listed in ../shared/CRTK.md, which the last test reads when it is there.
DVRK_SUMS = {
    "crtk_msgs/StringStamped": "5e3e46086181199270f1ac3a28a5977f",
    "crtk_msgs/OperatingState": "b1bd4021639d9d9c5fbfff78d6ff3158",
    "geometry_msgs/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "sensor_msgs/JointState": "3066dcd76a6cfaef579bd0f34173e9fd",
}
CRTK_MD = SHARED / "CRTK.md"


def test_the_sums_are_those_the_shared_contract_lists():
    if not CRTK_MD.exists():
        missing(f"{CRTK_MD} is not beside this checkout")
    text = CRTK_MD.read_text()
    documented = dict(re.findall(r"`(\w+_msgs/\w+)`[^`]*?md5sum `([0-9a-f]{32})`", text))
    assert {k: documented.get(k) for k in DVRK_SUMS} == DVRK_SUMS


@pytest.mark.parametrize("name", sorted(DVRK_SUMS))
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
    assert kind._md5sum == DVRK_SUMS[name]

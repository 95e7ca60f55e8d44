"""The Piper driver against a real arm — skipped unless one is connected.

Run on a rig with one Piper on a CAN interface that is up at 1 Mbit/s::

    sudo ip link set can_left up type can bitrate 1000000   # or piper_sdk's can_activate.sh
    PATCHMON_PIPER_CAN=can_left pytest -q tests/drivers/test_piper_hardware.py

The test connects (enable sequence), reads the state, holds where the arm stands and
disconnects (the arm stays enabled, holding). It commands no motion: keep the arm's e-stop
button within reach anyway.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from drivers.piper import JointLimits, PiperArm, PiperConfig
from patchmon.kinematics import PIPER_URDF

CHANNEL = os.environ.get("PATCHMON_PIPER_CAN", "")

pytestmark = pytest.mark.skipif(
    not CHANNEL,
    reason="needs a real Piper: set PATCHMON_PIPER_CAN=<interface> (e.g. can_left, up at "
    "1 Mbit/s) to run tests/drivers/test_piper_hardware.py",
)


def test_real_arm_connects_reads_holds_and_disconnects_safely():
    limits = JointLimits.from_urdf(PIPER_URDF)
    arm = PiperArm("left", CHANNEL, limits, PiperConfig(interface="socketcan"))
    arm.connect()
    try:
        st = arm.state()
        assert st.finite()
        assert np.all(st.q[:6] >= limits.lower[:6] - 0.2)
        assert np.all(st.q[:6] <= limits.upper[:6] + 0.2)
        assert 0.0 <= st.q[6] <= 0.08
        held = arm.hold()
        time.sleep(0.5)
        assert np.allclose(arm.state().q[:6], held[:6], atol=0.02)  # it did not move
        c = arm.counters
        assert c.feedback > 50 and arm.fault is None
    finally:
        arm.disconnect()

"""A LeRobot ACT folder served by samtm-service, stepped through this client unchanged.

The folders and LeRobot's own `select_action` outputs come from
tools/lerobot/make_act_parity.py (LeRobot's save_pretrained), made at test time by
scripts/test.d/70-lerobot-parity.sh, which sets SAMTM_ACT_PARITY_DIR. Without it the test
is skipped with that reason.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

import samtm
from conftest import ServiceProcess

PARITY = os.environ.get("SAMTM_ACT_PARITY_DIR")


def cameras(folder: Path) -> list[str]:
    features = json.loads((folder / "config.json").read_text())["input_features"]
    return [k.removeprefix("observation.images.") for k, v in features.items() if v["type"] == "VISUAL"]


@pytest.mark.skipif(not PARITY, reason="SAMTM_ACT_PARITY_DIR not set (scripts/test.d/70-lerobot-parity.sh sets it)")
@pytest.mark.parametrize("name", ["one_camera", "three_cameras"])
def test_lerobot_act_actions_through_the_python_client(name, domain, tmp_path):
    folder = Path(PARITY) / name
    fx = load_file(str(folder / "parity.safetensors"))
    cams = cameras(folder)
    # The client needs each camera's role; a wrist camera is named so.
    roles = {c: ("wrist" if "wrist" in c else "external") for c in cams}
    svc = ServiceProcess(folder, f"act{uuid.uuid4().hex[:8]}", domain, tmp_path).start()
    try:
        svc.wait_ready()
        with samtm.Client(svc.name, domain=domain, views=roles) as client:
            for t in range(fx["state"].shape[0]):
                r = client.step({c: fx[f"images.{c}"][t] for c in cams}, proprio=fx["state"][t],
                                episode_start=(t == 0))
                np.testing.assert_allclose(r.action, fx["actions"][t], atol=1e-4, rtol=0)
    finally:
        svc.stop()

"""The ctypes mirror against the Rust crate's layout description (drift tests)."""

from __future__ import annotations

import copy
import json
import os
import subprocess
from pathlib import Path

import pytest

import samtm
from samtm import schema

from conftest import REPO, service_bin


def rust_layout() -> dict:
    """The layout as the Rust crate prints it now (`samtm-layout`, else `samtm-service layout`)."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "debug"
    for cmd in ([str(target / "samtm-layout")], [str(service_bin()), "layout"]):
        if Path(cmd[0]).exists():
            out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
            return json.loads(out)
    pytest.fail("neither samtm-layout nor samtm-service is built (cargo build -p samtm-shm-schemas -p samtm-service)")


def test_shipped_layout_equals_the_rust_crate():
    shipped = schema.load_layout()
    assert shipped == rust_layout(), (
        "client/python/samtm/layout.json is stale: regenerate it with "
        "`cargo run -p samtm-shm-schemas --bin samtm-layout > client/python/samtm/layout.json`"
    )


def test_mirror_matches_the_rust_crate():
    schema.check_layout(rust_layout())


@pytest.mark.parametrize("edit", [
    lambda l: l["types"]["RequestHeader"].__setitem__("size", 200),
    lambda l: l["types"]["ResponseHeader"]["fields"][3].__setitem__("offset", 16),
    lambda l: l["types"]["ViewDesc"].__setitem__("type_name", "samtm::ViewDescV2"),
    lambda l: l.__setitem__("protocol_version", 99),
    lambda l: l["types"]["RequestHeader"]["fields"].pop(),
])
def test_a_drifted_layout_is_a_clear_error(edit, tmp_path):
    layout = copy.deepcopy(schema.load_layout())
    edit(layout)
    path = tmp_path / "layout.json"
    path.write_text(json.dumps(layout))
    with pytest.raises(samtm.LayoutMismatch, match="differ"):
        samtm.Client("anything", timeout=0.1, layout_path=str(path))


def test_request_plan_matches_the_rust_slice_layout():
    # RequestLayout::plan: image, optional labels per view, proprio 4-byte aligned, then task.
    import numpy as np
    from samtm.request import plan_request, prepare_views

    l = schema.load_layout()
    views = prepare_views(
        {"external": np.zeros((3, 5, 3), np.uint8), "wrist": np.zeros((2, 3, 3), np.uint8)},
        {"external": np.zeros((3, 5), np.uint8)}, {}, l["enums"]["ViewRole"], l["limits"])
    plan = plan_request(views, 9, 6)
    assert [(v.image_offset, v.seg_offset) for v in plan.views] == [(0, 45), (60, -1)]
    assert plan.proprio_offset == 80 and plan.task_offset == 116 and plan.total_len == 122

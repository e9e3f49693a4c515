"""scene.background_points: points on a static body's upward faces inside the workspace."""
import os
import sys

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import scene  # noqa: E402


class _Matrix:
    def __init__(self, m):
        self.m = m

    def cpu(self):
        return self

    def numpy(self):
        return self.m


class _Pose:
    """A sapien-like pose: to_transformation_matrix()[0].cpu().numpy()."""

    def __init__(self, m):
        self.m = m

    def to_transformation_matrix(self):
        return [_Matrix(self.m)]


class _Body:
    def __init__(self, mesh, pose):
        self.mesh, self.pose = mesh, _Pose(pose)


def test_points_lie_on_the_top_inside_the_range(monkeypatch):
    # A 2 x 2 x 0.2 m slab whose top is at world z = 0 (moved down by 0.1 m).
    mesh = trimesh.creation.box(extents=[2.0, 2.0, 0.2])
    pose = np.eye(4)
    pose[2, 3] = -0.1
    monkeypatch.setattr(scene, "body_mesh", lambda body: body.mesh)
    body = _Body(mesh, pose)
    pts = scene.background_points(body, 500, [[-0.5, 0.3], [-0.2, 0.6]], seed=0)
    world = pts + pose[:3, 3]
    assert pts.shape == (500, 3)
    np.testing.assert_allclose(world[:, 2], 0.0, atol=1e-9)
    assert (world[:, 0] >= -0.5).all() and (world[:, 0] <= 0.3).all()
    assert (world[:, 1] >= -0.2).all() and (world[:, 1] <= 0.6).all()
    # Spread over the range, not bunched: every quarter of it has points.
    assert len({(x > -0.1, y > 0.2) for x, y in world[:, :2]}) == 4
    # A range off the body cannot be filled.
    with pytest.raises(SystemExit):
        scene.background_points(body, 10, [[5.0, 6.0], [5.0, 6.0]], seed=0)

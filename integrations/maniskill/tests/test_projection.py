"""scene.project: OpenCV pinhole conventions, normalisation and z-buffer visibility."""
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import scene  # noqa: E402

W = H = 8
K = np.array([[4.0, 0, 4.0], [0, 4.0, 4.0], [0, 0, 1]])
E = np.hstack([np.eye(3), np.zeros((3, 1))])  # camera at the origin looking along +z


def test_projection_and_visibility():
    depth = np.full((H, W), 2.0)
    depth[0, 0] = 0.5  # an occluder in front of the top-left pixel
    world = np.array([
        [0.0, 0.0, 2.0],     # optical axis -> u = v = 4, centre of pixel (4, 4)'s corner
        [0.25, -0.5, 1.0],   # u = 5, v = 2 -> but depth there is 2.0: occluded
        [-1.9, -1.9, 2.0],   # u = v = 0.2 -> pixel (0, 0), behind the occluder
        [0.0, 0.0, -1.0],    # behind the camera
        [10.0, 0.0, 2.0],    # outside the image
        [0.25, -0.5, 2.0],   # u = 4.5, v = 3 -> pixel (4, 3), depth matches
    ])
    pts, vis = scene.project(world, K, E, depth)
    assert pts.dtype == np.float32 and vis.dtype == np.uint8
    np.testing.assert_allclose(pts[0], [0.5, 0.5])
    np.testing.assert_allclose(pts[5], [4.5 / W, 3.0 / H])
    assert vis.tolist() == [1, 0, 0, 0, 0, 1]
    assert np.isfinite(pts).all()

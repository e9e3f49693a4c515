"""Per view and class, at six steps of one episode: the mask's pixels, and the share of them
whose nearest visible tracked point of the class lies within 3 px (a query point there gets a
ground-truth track in planner training; farther, weight 0: train/src/queries.rs).

    wrist_coverage.py EPISODE.safetensors"""
import sys

import numpy as np
sys.path.insert(0, 'integrations/maniskill')
from samtm_episode import read_episode, tensor_names
meta, t = read_episode(sys.argv[1])
for view in ('hand_camera', 'base_camera'):
    n = tensor_names(view)
    seg, pts, vis, cls = t[n['seg']], t[n['points']], t[n['visible']], t[n['class']]
    T = seg.shape[0]
    for step in sorted(set([0, T // 4, T // 3, T // 2, 3 * T // 4, T - 1])):
        row = []
        for c in (1, 2, 3):
            yy, xx = np.nonzero(seg[step] == c)
            if len(yy) == 0:
                row.append(f"{c}: 0 px"); continue
            p = pts[step][(cls == c) & (vis[step] > 0)] * np.array([seg.shape[2], seg.shape[1]])
            if len(p) == 0:
                row.append(f"{c}: {len(yy)} px, no visible pts"); continue
            q = np.stack([xx + 0.5, yy + 0.5], 1)
            d = np.sqrt(((q[:, None, :] - p[None, :, :]) ** 2).sum(-1)).min(1)
            row.append(f"{c}: {len(yy)} px, {np.mean(d <= 3) * 100:.0f}% <=3px")
        print(view, step, ' | '.join(row))

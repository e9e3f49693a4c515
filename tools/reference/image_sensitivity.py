"""How much a trained policy's spatial output depends on its images, read in the PyTorch
reference (the same weights and equations as the candle model; FIXTURES.md).

For frames of two held-out episodes it prints, per pair of frames: the relative change of the
image tokens and of the spatial output (the one token per step the temporal transformer gets),
then, for one frame, where the spatial CLS token attends in each layer (image tokens, track
tokens, text) and the norms of the residual contributions. A policy whose spatial output
changes by a few per cent between frames that differ everywhere has, in effect, no image input.

    image_sensitivity.py --checkpoint DIR --episodes A.safetensors B.safetensors [--steps 0 40]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from safetensors.numpy import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from samtm_ref.checkpoint import load_checkpoint  # noqa: E402


def frames(ep: dict, views: list[str], t: int) -> list[torch.Tensor]:
    return [torch.tensor(ep[f"obs/{v}/rgb"][t]).permute(2, 0, 1)[None].float() for v in views]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--episodes", nargs=2, required=True, help="two episode files (held out from training)")
    ap.add_argument("--steps", nargs=2, type=int, default=[0, 40])
    a = ap.parse_args(argv)
    cfg, _, pol = load_checkpoint(Path(a.checkpoint))
    views = [v["name"] for v in cfg["views"]]
    eps = [load_file(p) for p in a.episodes]
    d = pol.dims
    tracks = torch.zeros(1, d.num_views, d.horizon, d.num_points, 2)  # sensitivity to images alone
    task = torch.zeros(1, d.task_dim)
    with torch.no_grad():
        out = {}
        for i, ep in enumerate(eps):
            for t in a.steps:
                x = frames(ep, views, t)
                tok = torch.cat([enc(xx) for enc, xx in zip(pol.image_encoders, x)], 1)
                out[(i, t)] = (tok, pol.spatial(x, tracks, task))
        t0, t1 = a.steps
        for p, q in [((0, t0), (1, t0)), ((0, t1), (1, t1)), ((0, t0), (0, t1))]:
            (ta, sa), (tb, sb) = out[p], out[q]
            print(f"episode {p[0]} step {p[1]} vs episode {q[0]} step {q[1]}: image tokens change "
                  f"{float((ta - tb).norm() / ta.norm()):.3f}, spatial output change "
                  f"{float((sa - sb).norm() / sa.norm()):.4f} (|spatial output| {float(sa.norm()):.1f})")

        x = frames(eps[0], views, t1)
        img = torch.cat([enc(xx) for enc, xx in zip(pol.image_encoders, x)], 1) + pol.img_patch_pos_embed
        trk = pol.track_tokens(pol._guided_tracks(tracks))
        toks = [img, trk] + ([pol.language_encoder_spatial(task).unsqueeze(1)] if d.language_token else [])
        h = torch.cat(toks, 1)
        h = h + pol.modality_embed[0, pol.modality_index(img.shape[1], trk.shape[1])].unsqueeze(0)
        h = torch.cat([pol.spatial_token.expand(1, -1, -1), h], 1)
        ni, nt = img.shape[1], trk.shape[1]
        for li, (n1, attn, n2, ff) in enumerate(pol.spatial_transformer.layers):
            y = n1.norm(h)
            q, k, _ = (z.reshape(1, -1, attn.heads, attn.head_dim).transpose(1, 2) for z in attn.qkv(y).chunk(3, dim=-1))
            w = (q @ k.transpose(-1, -2) * attn.head_dim ** -0.5).softmax(-1)[0, :, 0]  # (heads, tokens)
            img_w = w[:, 1:1 + ni]
            print(f"layer {li}: CLS attention per head on images {img_w.sum(-1).numpy().round(3)}, "
                  f"largest single image token {img_w.max(-1).values.numpy().round(3)} (uniform: {1 / ni:.3f}), "
                  f"tracks {w[:, 1 + ni:1 + ni + nt].sum(-1).numpy().round(3)}")
            a_out = attn(y, None)
            h = h + a_out
            f_out = ff(n2.norm(h))
            h = h + f_out
            print(f"         |attention out| {float(a_out[0, 0].norm()):.2f}, |feed-forward out| "
                  f"{float(f_out[0, 0].norm()):.2f}, |CLS residual| {float(h[0, 0].norm()):.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

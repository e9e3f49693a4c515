#!/usr/bin/env python3
"""Writes LeRobot ACT checkpoints with LeRobot itself, and LeRobot's outputs on fixed inputs.

For each configuration this builds a randomly initialised `ACTPolicy` (LeRobot's own class, no
ImageNet download: `pretrained_backbone_weights=None`), gives its frozen batch norms random
statistics (so a loader that ignores them fails), writes it with `save_pretrained` together with
the pre- and post-processor pipelines (current format: normalisation in
`policy_{pre,post}processor_step_*.safetensors`), then runs LeRobot's inference path on seeded
uint8 camera frames and states:

    raw observation -> preprocessor -> predict_action_chunk / select_action -> postprocessor

and stores the inputs and the outputs in `<dir>/parity.safetensors`:
    images.<camera>  (S, H, W, 3) uint8   the frames as a client sends them
    state            (S, d) f32           observation.state
    chunks           (S, k, A) f32        the de-normalised chunk of each step
    actions          (S, A) f32           `select_action`'s action of each step (ensembled
                                          or taken from the queue, as the config says)

`--legacy` also writes a copy in the older format (statistics as buffers inside
model.safetensors, no processor files). The ResNet-18 backbone alone is 44 MB, so the
checkpoints are made at test time rather than committed. Run with the python of a venv that has
`lerobot` (scripts/lerobot-setup).

    make_act_parity.py --out DIR [--full] [--steps 6] [--legacy]
"""

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.act.processor_act import make_act_pre_post_processors

VIS, STATE, ACT = FeatureType.VISUAL, FeatureType.STATE, FeatureType.ACTION

# name -> (cameras {name: (H, W)}, state dim, action dim, ACTConfig overrides, norm modes)
CONFIGS = {
    # One camera, post-norm, ReLU, chunk execution (n_action_steps < chunk).
    "one_camera": (
        {"top": (96, 128)},
        6,
        6,
        dict(dim_model=64, n_heads=4, dim_feedforward=128, n_encoder_layers=2, n_decoder_layers=1,
             chunk_size=10, n_action_steps=4, pre_norm=False, feedforward_activation="relu",
             use_vae=True, latent_dim=8, n_vae_encoder_layers=1),
        {VIS: NormalizationMode.MEAN_STD, STATE: NormalizationMode.MEAN_STD,
         ACT: NormalizationMode.MEAN_STD},
    ),
    # Three cameras of different sizes, pre-norm, GELU, two decoder layers, temporal ensembling,
    # min-max normalisation of state and action.
    "three_cameras": (
        {"front": (64, 64), "wrist": (48, 64), "side": (64, 96)},
        9,
        7,
        dict(dim_model=32, n_heads=2, dim_feedforward=64, n_encoder_layers=3, n_decoder_layers=2,
             chunk_size=8, n_action_steps=1, temporal_ensemble_coeff=0.01, pre_norm=True,
             feedforward_activation="gelu", use_vae=False),
        {VIS: NormalizationMode.MEAN_STD, STATE: NormalizationMode.MIN_MAX,
         ACT: NormalizationMode.MIN_MAX},
    ),
}

# LeRobot's defaults (dim_model 512, 4 + 1 layers, chunk 100), two cameras at 480 x 640.
FULL = {
    "full_two_cameras": (
        {"top": (480, 640), "wrist": (480, 640)},
        14,
        14,
        dict(n_action_steps=100),
        {VIS: NormalizationMode.MEAN_STD, STATE: NormalizationMode.MEAN_STD,
         ACT: NormalizationMode.MEAN_STD},
    ),
}


def random_stats(gen, cameras, d_state, d_action):
    def vec(n, lo, hi):
        return torch.rand(n, generator=gen) * (hi - lo) + lo

    stats = {}
    for cam in cameras:
        stats[f"observation.images.{cam}"] = {
            "mean": vec(3, 0.3, 0.6).reshape(3, 1, 1),
            "std": vec(3, 0.15, 0.3).reshape(3, 1, 1),
            "min": torch.zeros(3, 1, 1),
            "max": torch.ones(3, 1, 1),
        }
    for key, d in (("observation.state", d_state), ("action", d_action)):
        lo = vec(d, -2.0, -0.5)
        stats[key] = {"mean": vec(d, -0.5, 0.5), "std": vec(d, 0.2, 1.5), "min": lo,
                      "max": lo + vec(d, 0.5, 3.0)}
    return stats


def randomise_frozen_batch_norms(policy, gen):
    for name, buf in policy.model.backbone.named_buffers():
        if name.endswith("running_mean"):
            buf.copy_(torch.randn(buf.shape, generator=gen) * 0.1)
        elif name.endswith("running_var"):
            buf.copy_(torch.rand(buf.shape, generator=gen) * 0.5 + 0.75)
        elif name.endswith("weight"):
            buf.copy_(torch.rand(buf.shape, generator=gen) * 0.5 + 0.75)
        elif name.endswith("bias"):
            buf.copy_(torch.randn(buf.shape, generator=gen) * 0.1)


def observation(cameras, images, state, t):
    """LeRobot's observation dict for step t: images float (3, H, W) in [0, 1], as a robot's."""
    obs = {f"observation.images.{c}": torch.from_numpy(images[c][t]).permute(2, 0, 1).float() / 255.0
           for c in cameras}
    obs["observation.state"] = torch.from_numpy(state[t])
    return obs


def build(name, spec, out, steps, legacy, seed):
    cameras, d_state, d_action, overrides, norm = spec
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    inputs = {f"observation.images.{c}": PolicyFeature(type=VIS, shape=(3, h, w))
              for c, (h, w) in cameras.items()}
    inputs["observation.state"] = PolicyFeature(type=STATE, shape=(d_state,))
    outputs = {"action": PolicyFeature(type=ACT, shape=(d_action,))}
    cfg = ACTConfig(input_features=inputs, output_features=outputs, device="cpu",
                    pretrained_backbone_weights=None, normalization_mapping={k.value: v for k, v in norm.items()},
                    **overrides)
    policy = ACTPolicy(cfg)
    with torch.no_grad():
        randomise_frozen_batch_norms(policy, gen)
    policy.eval()
    stats = random_stats(gen, cameras, d_state, d_action)
    pre, post = make_act_pre_post_processors(cfg, dataset_stats=stats)

    d = out / name
    if d.exists():
        shutil.rmtree(d)
    d.mkdir(parents=True)
    policy.save_pretrained(d)
    pre.save_pretrained(d)
    post.save_pretrained(d)

    rng = np.random.default_rng(seed)
    images = {c: rng.integers(0, 256, size=(steps, h, w, 3), dtype=np.uint8) for c, (h, w) in cameras.items()}
    state = rng.normal(size=(steps, d_state)).astype(np.float32)
    chunks, actions = [], []
    policy.reset()
    with torch.no_grad():
        for t in range(steps):
            batch = pre(observation(cameras, images, state, t))
            chunks.append(post(policy.predict_action_chunk(batch))[0])
            actions.append(post(policy.select_action(batch))[0])
    tensors = {f"images.{c}": torch.from_numpy(v) for c, v in images.items()}
    tensors["state"] = torch.from_numpy(state)
    tensors["chunks"] = torch.stack(chunks).contiguous()
    tensors["actions"] = torch.stack(actions).contiguous()
    save_file(tensors, str(d / "parity.safetensors"))
    print(f"{name}: {sum(p.numel() for p in policy.parameters()) / 1e6:.1f} M parameters, "
          f"chunk {tuple(tensors['chunks'].shape[1:])}, {steps} steps -> {d}")

    if legacy:
        legacy_dir = out / f"{name}_legacy"
        if legacy_dir.exists():
            shutil.rmtree(legacy_dir)
        legacy_dir.mkdir()
        weights = load_file(str(d / "model.safetensors"))
        for key, s in stats.items():
            if key == "action":
                prefix = "unnormalize_outputs.buffer_action"
            else:
                prefix = "normalize_inputs.buffer_" + key.replace(".", "_")
            for stat, v in s.items():
                weights[f"{prefix}.{stat}"] = v.contiguous()
        save_file(weights, str(legacy_dir / "model.safetensors"))
        shutil.copy(d / "config.json", legacy_dir / "config.json")
        shutil.copy(d / "parity.safetensors", legacy_dir / "parity.safetensors")
    return policy, pre, post, images, state


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--full", action="store_true", help="LeRobot's default sizes instead of the small ones")
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--legacy", action="store_true", help="also write the older in-model statistics format")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(2)
    configs = FULL if args.full else CONFIGS
    for i, (name, spec) in enumerate(configs.items()):
        build(name, spec, args.out, args.steps, args.legacy, args.seed + i)
    (args.out / "configs.json").write_text(json.dumps(sorted(configs), indent=1))


if __name__ == "__main__":
    main()

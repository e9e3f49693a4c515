#!/usr/bin/env python3
"""Convert official ATM checkpoints (PyTorch state_dicts) into a samtm checkpoint directory.

    convert_atm_checkpoint.py --planner track_transformer.ckpt --policy policy.ckpt --out DIR
                              [--variant atm|bc] [--views N:R,N:R] [--dims JSON] [--force] [--trust-pickle]

Writes DIR/config.json (preset "atm"), DIR/planner.safetensors (planner keys, no prefix) and
DIR/policy.safetensors (policy keys without `track.*`: the planner lives in planner.safetensors).
All tensors become f32 (bf16/f16 upcast); BatchNorm `num_batches_tracked` counters and the aliased
`extra_encoder.proprio_mlp.0.*` key are dropped; the two text encoders are kept (the BC variant
uses them, the ATM variant carries them unused). Every key and shape is checked against the ATM
architecture; the directory is written to a temporary name and renamed.

The official code reloads `track.*` from the planner's own checkpoint when it loads a policy; so
does this tool when --planner is given (otherwise the policy file's `track.*` is used).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent / "reference"))
from samtm_ref import ATM_PLANNER, ATM_POLICY, TrackPlanner, TrackPolicy  # noqa: E402
from samtm_ref.checkpoint import checkpoint_config  # noqa: E402
from samtm_ref.config import planner_from_dict, policy_from_dict  # noqa: E402

ALIAS_PREFIX = "extra_encoder.proprio_mlp.0."
FLOAT_DTYPES = (torch.float32, torch.bfloat16, torch.float16, torch.float64)


class ConversionError(Exception):
    pass


def load_state_dict(path: Path, trust_pickle: bool) -> dict[str, torch.Tensor]:
    """A plain state_dict, or one nested under 'state_dict' / 'model' (optionally 'module.'-prefixed)."""
    if not path.is_file():
        raise ConversionError(f"{path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as e:  # torch raises several types for a bad or untrusted pickle
        hint = "" if trust_pickle else " (if the file holds trusted non-tensor objects, pass --trust-pickle)"
        raise ConversionError(f"{path}: cannot load: {e}{hint}") from e
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj:
        raise ConversionError(f"{path}: expected a state_dict (a dict of tensors), got {type(obj).__name__}")
    non_tensor = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if non_tensor:
        raise ConversionError(f"{path}: entries that are not tensors: {non_tensor[:5]}")
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module.") :]: v for k, v in obj.items()}
    return dict(obj)


def to_f32(name: str, t: torch.Tensor) -> torch.Tensor:
    if t.dtype not in FLOAT_DTYPES:
        raise ConversionError(f"{name}: unexpected dtype {t.dtype} (expected a float tensor)")
    return t.detach().to(torch.float32).contiguous().clone()


def clean(sd: dict[str, torch.Tensor], source: str, alias_of: str | None) -> dict[str, torch.Tensor]:
    out = {}
    for k, v in sd.items():
        if k.endswith("num_batches_tracked"):
            continue
        if k.startswith(ALIAS_PREFIX):
            if alias_of is None:
                raise ConversionError(f"{source}: unexpected key {k}")
            target = alias_of + k[len(ALIAS_PREFIX) :]
            if target not in sd:
                raise ConversionError(f"{source}: {k} aliases {target}, which is missing")
            if sd[target].shape != v.shape or not torch.equal(sd[target].float(), v.float()):
                raise ConversionError(f"{source}: {k} is expected to alias {target} but holds other values")
            continue
        out[k] = to_f32(f"{source}:{k}", v)
    return out


def check_against(expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor], source: str) -> None:
    want = {k: tuple(v.shape) for k, v in expected.items() if not k.endswith("num_batches_tracked")}
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    errors = [f"missing key {k} (expected shape {want[k]})" for k in missing]
    errors += [f"unexpected key {k} (shape {tuple(got[k].shape)})" for k in unexpected]
    errors += [
        f"{k}: shape {tuple(got[k].shape)}, expected {want[k]}"
        for k in sorted(set(want) & set(got))
        if tuple(got[k].shape) != want[k]
    ]
    if errors:
        shown = "\n  ".join(errors[:20])
        more = f"\n  ... and {len(errors) - 20} more" if len(errors) > 20 else ""
        raise ConversionError(f"{source} does not match the ATM architecture:\n  {shown}{more}")


def convert(planner_path: Path | None, policy_path: Path, planner_dims, pol_dims, trust_pickle: bool):
    """Returns (planner tensors, policy tensors without track.*), checked against the dimensions."""
    with torch.device("meta"):  # shapes only, no memory
        ref_planner = TrackPlanner(planner_dims).state_dict()
        ref_policy = TrackPolicy(pol_dims, planner_dims).state_dict()
    last_group = f"extra_encoder.encoders.{len(pol_dims.proprio_dims) - 1}.0."
    policy_sd = clean(load_state_dict(policy_path, trust_pickle), str(policy_path), last_group)
    embedded = {k[len("track.") :]: v for k, v in policy_sd.items() if k.startswith("track.")}
    policy_only = {k: v for k, v in policy_sd.items() if not k.startswith("track.")}
    check_against({k: v for k, v in ref_policy.items() if not k.startswith("track.")}, policy_only, str(policy_path))
    if planner_path is not None:
        planner = clean(load_state_dict(planner_path, trust_pickle), str(planner_path), None)
        source = str(planner_path)
    elif embedded:
        planner, source = embedded, f"{policy_path} (track.*)"
    else:
        raise ConversionError(f"{policy_path} holds no track.* planner and no --planner file was given")
    check_against(ref_planner, planner, source)
    if embedded and planner_path is not None:
        check_against(ref_planner, embedded, f"{policy_path} (track.*)")
    return planner, policy_only


def dims_for(variant: str, dims_json: Path | None):
    """ATM's dimensions, or those of a JSON file with "planner" and "policy" objects (spec.json
    keys) for ATM-architecture models trained at other sizes; variant sets the BC switches."""
    if dims_json is None:
        planner, policy = ATM_PLANNER, ATM_POLICY
    else:
        try:
            spec = json.loads(dims_json.read_text())
            planner, policy = planner_from_dict(spec["planner"]), policy_from_dict(spec["policy"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConversionError(f"--dims {dims_json}: {e}") from e
    bc = variant == "bc"
    return planner, replace(policy, zero_tracks=bc, language_token=bc)


def write_dir(out: Path, planner, policy, config: dict, force: bool) -> None:
    if out.exists() and not force:
        raise ConversionError(f"{out} exists (pass --force to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        save_file(planner, str(tmp / "planner.safetensors"), metadata={"format": "pt"})
        save_file(policy, str(tmp / "policy.safetensors"), metadata={"format": "pt"})
        (tmp / "config.json").write_text(json.dumps(config, indent=2) + "\n")
        for f in tmp.iterdir():
            f.chmod(0o644)
        tmp.chmod(0o755)
        if out.exists():
            old = out.parent / f".{out.name}.old"
            shutil.rmtree(old, ignore_errors=True)
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def parse_views(text: str, num_views: int) -> list[dict]:
    views = []
    for item in text.split(","):
        name, _, role = item.partition(":")
        if not name or role not in ("external", "wrist"):
            raise ConversionError(f"--views: {item!r} is not NAME:external or NAME:wrist")
        views.append({"name": name, "role": role})
    if len(views) != num_views:
        raise ConversionError(f"--views lists {len(views)} views, the policy has {num_views}")
    return views


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planner", type=Path, help="official Track Transformer .ckpt (state_dict)")
    ap.add_argument("--policy", type=Path, required=True, help="official BCViLTPolicy .ckpt (state_dict)")
    ap.add_argument("--out", type=Path, required=True, help="samtm checkpoint directory to write")
    ap.add_argument("--variant", choices=("atm", "bc"), default="atm", help="bc: zero tracks + text tokens")
    ap.add_argument(
        "--views",
        default="base_camera:external,hand_camera:wrist",
        help="NAME:ROLE per view in the policy's order (ATM's data: agentview:external,eye_in_hand:wrist)",
    )
    ap.add_argument("--dims", type=Path, help='JSON with "planner" and "policy" dimensions (default: ATM\'s)')
    ap.add_argument("--force", action="store_true", help="replace --out if it exists")
    ap.add_argument("--trust-pickle", action="store_true", help="allow arbitrary pickled objects (trusted files only)")
    args = ap.parse_args(argv)
    try:
        planner_dims, pol_dims = dims_for(args.variant, args.dims)
        views = parse_views(args.views, pol_dims.num_views)
        planner, policy = convert(args.planner, args.policy, planner_dims, pol_dims, args.trust_pickle)
        config = checkpoint_config(planner_dims, pol_dims, preset="atm", variant=args.variant, views=views)
        write_dir(args.out, planner, policy, config, args.force)
    except ConversionError as e:
        print(f"convert_atm_checkpoint: error: {e}", file=sys.stderr)
        return 2
    n_pl = sum(v.numel() for v in planner.values())
    n_po = sum(v.numel() for v in policy.values())
    print(f"wrote {args.out}: planner {len(planner)} tensors ({n_pl:,} values), policy {len(policy)} tensors ({n_po:,} values)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

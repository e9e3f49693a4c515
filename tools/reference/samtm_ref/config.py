"""Network dimensions of the reference planner and policy (the spec.json keys of FIXTURES.md)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields


@dataclass(frozen=True)
class PlannerDims:
    image_size: int = 128
    patch_size: int = 16
    num_points: int = 32
    horizon: int = 16
    track_patch: int = 4
    width: int = 384
    depth: int = 8
    heads: int = 8
    head_dim: int = 48
    mlp_dim: int = 1536
    task_dim: int = 768

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def time_tokens(self) -> int:
        return self.horizon // self.track_patch

    def validate(self) -> None:
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} not divisible by patch_size {self.patch_size}")
        if self.horizon % self.track_patch:
            raise ValueError(f"horizon {self.horizon} not divisible by track_patch {self.track_patch}")
        if self.width % 4:
            raise ValueError(f"width {self.width} must be divisible by 4 (2-D sin-cos table)")


@dataclass(frozen=True)
class PolicyDims:
    image_size: int = 128
    num_views: int = 2
    num_points: int = 32
    horizon: int = 16
    patch_mid_channels: int = 64
    spatial_width: int = 128
    spatial_depth: int = 7
    spatial_heads: int = 8
    spatial_head_dim: int = 120
    spatial_mlp_dim: int = 256
    shared_point_dims: int = 16
    spatial_out_dim: int = 64
    temporal_width: int = 64
    temporal_depth: int = 4
    temporal_heads: int = 6
    temporal_head_dim: int = 64
    temporal_mlp_dim: int = 256
    window: int = 10
    head_hidden: int = 1024
    action_dim: int = 7
    chunk: int = 1
    proprio_dims: tuple = (7, 2)
    task_dim: int = 768
    zero_tracks: bool = False
    language_token: bool = False

    @property
    def patches_per_view(self) -> int:
        # conv k7 s2 p3 halves the image, then the k8 s8 projection.
        return (self.image_size // 16) ** 2

    @property
    def head_in(self) -> int:
        return self.temporal_width + self.num_views * self.horizon * self.num_points * 2

    def validate(self) -> None:
        if self.image_size % 16:
            raise ValueError(f"policy image_size {self.image_size} must be divisible by 16")
        if self.spatial_out_dim != self.temporal_width:
            raise ValueError("spatial_out_dim must equal temporal_width")
        if not 1 <= self.num_views <= 4:
            raise ValueError(f"num_views {self.num_views} must be in 1..4")
        if not 0 <= self.shared_point_dims < self.spatial_width:
            raise ValueError("shared_point_dims must be in [0, spatial_width)")


# Keys of samtm's Rust configs that only matter for training (or that this reference handles as a
# constraint); accepted and ignored here.
_TRAINING_ONLY = {"dropout", "mask_ratio", "drop_path"}


def _from_dict(cls, d: dict):
    names = {f.name for f in fields(cls)}
    d = {k: v for k, v in d.items() if k not in _TRAINING_ONLY}
    view_points = d.pop("view_points", None)
    if view_points and len(set(view_points)) != 1:
        raise ValueError(f"the reference needs the same number of points in every view, got {view_points}")
    if view_points:
        d["num_points"] = view_points[0]
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} keys: {sorted(unknown)}")
    if "proprio_dims" in d:
        d["proprio_dims"] = tuple(int(x) for x in d["proprio_dims"])
    return cls(**d)


def planner_from_dict(d: dict) -> PlannerDims:
    return _from_dict(PlannerDims, d)


def policy_from_dict(d: dict) -> PolicyDims:
    return _from_dict(PolicyDims, d)


def to_dict(dims) -> dict:
    d = asdict(dims)
    if "proprio_dims" in d:
        d["proprio_dims"] = list(d["proprio_dims"])
    return d


ATM_PLANNER = PlannerDims()
ATM_POLICY = PolicyDims()
ATM_BC_POLICY = PolicyDims(zero_tracks=True, language_token=True)

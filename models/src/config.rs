//! Network dimensions. Field names match the golden fixtures' `spec.json` (tools/reference), so a
//! spec's `planner` / `policy` object deserialises directly into these types.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

fn default_planner_dropout() -> f32 {
    0.2
}
fn default_mask_ratio() -> f32 {
    0.5
}
fn default_policy_dropout() -> f32 {
    0.1
}
fn default_drop_path() -> f32 {
    0.1
}

/// Track Transformer (the planner) dimensions; see docs/atm-reference.md §1.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    /// Square input frame side in pixels.
    pub image_size: usize,
    /// Image patch side (Conv2d kernel and stride).
    pub patch_size: usize,
    /// Default query points per view (the network itself accepts any N).
    pub num_points: usize,
    /// Predicted future steps T.
    pub horizon: usize,
    /// Time steps per track token (Conv1d kernel and stride); divides `horizon`.
    pub track_patch: usize,
    /// Transformer width.
    pub width: usize,
    /// Number of transformer layers.
    pub depth: usize,
    /// Query heads (keys and values are one shared head: multi-query attention).
    pub heads: usize,
    /// Width of every head.
    pub head_dim: usize,
    /// Feed-forward hidden width.
    pub mlp_dim: usize,
    /// Task embedding size E.
    pub task_dim: usize,
    /// Dropout probability in training mode.
    #[serde(default = "default_planner_dropout")]
    pub dropout: f32,
    /// Probability that a patch token is replaced by the mask token in training mode.
    #[serde(default = "default_mask_ratio")]
    pub mask_ratio: f32,
}

impl PlannerConfig {
    /// Image patches per frame.
    pub fn num_patches(&self) -> usize {
        let side = self.image_size / self.patch_size;
        side * side
    }
    /// Track tokens per point.
    pub fn track_tokens_per_point(&self) -> usize {
        self.horizon / self.track_patch
    }
    /// Checks divisibility and non-zero sizes.
    pub fn validate(&self) -> Result<()> {
        let nonzero = [
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("num_points", self.num_points),
            ("horizon", self.horizon),
            ("track_patch", self.track_patch),
            ("width", self.width),
            ("depth", self.depth),
            ("heads", self.heads),
            ("head_dim", self.head_dim),
            ("mlp_dim", self.mlp_dim),
            ("task_dim", self.task_dim),
        ];
        for (name, v) in nonzero {
            if v == 0 {
                return invalid(format!("planner.{name} must be > 0"));
            }
        }
        if !self.image_size.is_multiple_of(self.patch_size) {
            return invalid(format!(
                "planner.image_size {} is not a multiple of patch_size {}",
                self.image_size, self.patch_size
            ));
        }
        if !self.horizon.is_multiple_of(self.track_patch) {
            return invalid(format!(
                "planner.horizon {} is not a multiple of track_patch {}",
                self.horizon, self.track_patch
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) || !(0.0..=1.0).contains(&self.mask_ratio) {
            return invalid("planner.dropout must be in [0, 1) and mask_ratio in [0, 1]".into());
        }
        Ok(())
    }
}

/// Track-guided policy dimensions; see docs/atm-reference.md §2 and tools/reference/FIXTURES.md.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    /// Square input frame side in pixels (a multiple of 16: stride 2 then 8).
    pub image_size: usize,
    /// Number of camera views V (1..=4).
    pub num_views: usize,
    /// Query points per view, unless `view_points` says otherwise.
    pub num_points: usize,
    /// Track horizon T (must equal the planner's).
    pub horizon: usize,
    /// Channels of the first image conv.
    pub patch_mid_channels: usize,
    /// Spatial transformer width.
    pub spatial_width: usize,
    /// Spatial transformer layers.
    pub spatial_depth: usize,
    /// Spatial attention heads.
    pub spatial_heads: usize,
    /// Spatial head width.
    pub spatial_head_dim: usize,
    /// Spatial feed-forward hidden width.
    pub spatial_mlp_dim: usize,
    /// Track-token channels shared across views (the last ones; copied from view 0).
    pub shared_point_dims: usize,
    /// Output of `spatial_downsample` (must equal `temporal_width`).
    pub spatial_out_dim: usize,
    /// Temporal transformer width.
    pub temporal_width: usize,
    /// Temporal transformer layers.
    pub temporal_depth: usize,
    /// Temporal attention heads.
    pub temporal_heads: usize,
    /// Temporal head width.
    pub temporal_head_dim: usize,
    /// Temporal feed-forward hidden width.
    pub temporal_mlp_dim: usize,
    /// Steps of history the temporal transformer sees.
    pub window: usize,
    /// Hidden width of the action head MLP.
    pub head_hidden: usize,
    /// Action dimension A.
    pub action_dim: usize,
    /// Actions per chunk k (ATM: 1).
    pub chunk: usize,
    /// Sizes of the proprio groups (one token each); ATM: [7, 2].
    pub proprio_dims: Vec<usize>,
    /// Task embedding size E.
    pub task_dim: usize,
    /// BC baseline: predicted tracks replaced by zeros.
    pub zero_tracks: bool,
    /// Adds the spatial and temporal text tokens.
    pub language_token: bool,
    /// Per-view query counts; empty means `num_points` for every view.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub view_points: Vec<usize>,
    /// Dropout in training mode.
    #[serde(default = "default_policy_dropout")]
    pub dropout: f32,
    /// Stochastic depth on the feed-forward branch in training mode.
    #[serde(default = "default_drop_path")]
    pub drop_path: f32,
    /// The head also reads the newest step's (normalised) proprio and its change since the
    /// step before, scaled by [`HEAD_VELOCITY_SCALE`] (samtm's addition; ATM's head reads the
    /// CLS output and the tracks only). Through the temporal transformer alone the last step's
    /// motion arrives weakly, and the scripted demos' actions depend on it
    /// (docs/results/table1/findings.md, session 9).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_proprio: bool,
    /// The head's track input passes a BatchNorm (`policy_head.track_norm.*`) first (samtm's
    /// addition). The tracks are image coordinates in 0..1 whose spread over the demos is
    /// small (the tool's centroid: std 0.035-0.05), so unscaled they hardly move the head;
    /// a state MLP given the same points unstandardised fails (findings.md, session 9).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_track_norm: bool,
    /// The spatial token (the spatial transformer's CLS output after `spatial_downsample`)
    /// passes a BatchNorm (`spatial_token_norm.*`) before the temporal transformer (samtm's
    /// addition). Without it the token is dominated by a large input-independent offset
    /// (|x| up to 370 in trained runs) against a frame-to-frame change below 1, so the
    /// temporal transformer's LayerNorm leaves next to nothing of the images and every
    /// trained policy ignored them (findings.md, session 10).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub spatial_token_norm: bool,
    /// The head reads the plan instead of the scene (samtm's addition): the tracks'
    /// displacement from their first step (no absolute image positions), the proprio without
    /// its position (the first [`PLAN_HIDDEN_POSITION_DIMS`] values, the TCP's x, y, z) and the
    /// proprio change; not the CLS output (images, history). An inverse model of the planned
    /// motion, which generalises across object positions where cloning 5 demos does not
    /// (findings.md, session 14). Needs `head_proprio`; BC has no plan to read.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_plan: bool,
    /// With `head_plan`: sizes of consecutive groups of query points (over all views, in view
    /// order; a group never spans two views), e.g. SAMTM's gripper, tool and cube quotas and
    /// the wrist grid. Set, the head reads per group and step the mean displacement (2
    /// values) and the change of the group's spread (1: the rms distance to its centroid), 3T
    /// values per group, in place of every point's displacement: a compact plan (the
    /// per-point one is 2,048 inputs for about 400 training frames from 5 demos). Empty: per
    /// point. The groups are index ranges: a frame whose sampler redistributed a missing
    /// class's quota (rare on PullCubeTool's external view) mixes classes in a group.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub head_plan_groups: Vec<usize>,
    /// With `head_plan`: the head reads the TCP's height (z) too, not only its change; x and y
    /// stay hidden. The table does not move with the scene, so the height says how far down
    /// the grasp is without saying where the tool lies (closed loop the plan-head policies
    /// closed about 30 mm too high, findings.md, session 17).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_plan_height: bool,
    /// The head is one linear layer (no hidden layers; `head_hidden` unused). From a plan
    /// summary an action is close to a linear map of the planned motion (the controller's
    /// target is a displacement), and a linear map fitted on 5 demos extrapolates to scenes
    /// between and beyond them where an MLP falls back towards their mean (findings.md,
    /// session 18: the reach's slope against the tool's position was 0.5-0.6).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_linear: bool,
    /// With `head_plan`: the head does not read the proprio change either, only the plan and
    /// the proprio without its position. From 5 smooth demos the change since the last step
    /// predicts the next action well (a policy can copy its own motion instead of following
    /// the plan); closed loop the plan-head policies' actions followed the planned gripper
    /// motion with a correlation of 0.2-0.3 while the plan followed the tool with 0.8-0.9
    /// (findings.md, session 18).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_plan_without_change: bool,
    /// With `head_plan` and `head_track_norm`: in training, Gaussian noise of this std
    /// (standardised units, after the BatchNorm) is added to the head's plan input. The
    /// planner's plan on an unseen scene misses 5-10 % of the gripper's motion, a head fitted on
    /// the 5 demos' plans has seen none that far off, and closed loop each error moves the arm
    /// to scenes farther from the demos (the noise of DART-style imitation, on the plan). 0: off.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub head_plan_noise: f32,
    /// With `head_plan_groups`: the horizon steps (1..horizon, increasing) whose group summary
    /// the head reads, e.g. `[3, 7, 15]`; empty: every step. The summary of all 16 steps is
    /// 192 inputs for about 400 training frames of 5 demos, mostly redundant (neighbouring
    /// steps of one smooth plan), and a few steps carry the same direction in fewer inputs.
    /// Measured at 5 demos: worse, 0/40 for `[15]` and `[3, 7, 15]` against 3/40 reading
    /// every step (findings.md, session 26).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub head_plan_steps: Vec<usize>,
    /// With `head_plan_groups`: indices (increasing) of the groups whose summary the head
    /// reads, e.g. `[0, 3]` for SAMTM's gripper quota and the wrist grid; empty: every group.
    /// The gripper's planned motion is what an inverse model of the plan maps to an action;
    /// the tool's and the cube's let a head fitted on 5 scenes tell those scenes apart.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub head_plan_read_groups: Vec<usize>,
    /// With `head_plan_groups`: the head also reads, for every group after the first of its
    /// view (SAMTM's tool and cube beside the gripper on the external view), where the
    /// group's centroid lies now relative to the centroid of the view's first group (2
    /// values each). The offset from the gripper to the tool is what a reach has left to
    /// go, in the image and independent of where the scene lies in it (a shift of the whole
    /// view leaves it unchanged); with 5 demos alone a head could tell their scenes apart
    /// by it, with pseudo-labelled videos it has hundreds (findings.md, session 30). A grid
    /// view has one group, so ATM's grids add nothing.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub head_plan_relative: bool,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

/// Scale of the proprio change the head reads with `head_proprio`: one control step moves the
/// TCP by about a tenth of its normalised spread, so the change is brought to unit size.
pub const HEAD_VELOCITY_SCALE: f64 = 10.0;

/// Leading proprio values a `head_plan` head does not read: the TCP position (x, y, z), which
/// locates the arm in the scene; its change is read. With `head_plan_height` only x and y.
pub const PLAN_HIDDEN_POSITION_DIMS: usize = 3;

impl PolicyConfig {
    /// Query points of view `v`.
    pub fn points_of_view(&self, v: usize) -> usize {
        self.view_points.get(v).copied().unwrap_or(self.num_points)
    }
    /// Query points of all views, in view order.
    pub fn points_per_view(&self) -> Vec<usize> {
        (0..self.num_views)
            .map(|v| self.points_of_view(v))
            .collect()
    }
    /// Image tokens per view.
    pub fn patches_per_view(&self) -> usize {
        let side = self.image_size / 16;
        side * side
    }
    /// Track tokens over all views.
    pub fn total_points(&self) -> usize {
        self.points_per_view().iter().sum()
    }
    /// Temporal tokens per control step.
    pub fn tokens_per_step(&self) -> usize {
        2 + usize::from(self.language_token) + self.proprio_dims.len()
    }
    /// Leading proprio values the head does not read (0 without `head_plan`).
    pub fn plan_hidden_position_dims(&self) -> usize {
        match (self.head_plan, self.head_plan_height) {
            (false, _) => 0,
            (true, false) => PLAN_HIDDEN_POSITION_DIMS,
            (true, true) => PLAN_HIDDEN_POSITION_DIMS - 1,
        }
    }
    /// Proprio features the head reads: the proprio and its change (2P), or with
    /// `head_plan_without_change` the proprio alone (P), less the hidden position values.
    pub fn head_proprio_width(&self) -> usize {
        let blocks = if self.head_plan && self.head_plan_without_change {
            1
        } else {
            2
        };
        blocks * self.proprio_dim() - self.plan_hidden_position_dims()
    }
    /// Input width of the action head.
    pub fn head_input_dim(&self) -> usize {
        let tracks = self.head_track_dim();
        if self.head_plan {
            return tracks + self.head_proprio_width();
        }
        let proprio = if self.head_proprio {
            2 * self.proprio_dim()
        } else {
            0
        };
        self.temporal_width + tracks + proprio
    }
    /// Width of the head's track input: every point's T x 2 coordinates, or with
    /// `head_plan_groups` 3T values per group.
    pub fn head_track_dim(&self) -> usize {
        if self.head_plan && !self.head_plan_groups.is_empty() {
            self.plan_groups_read() * self.plan_steps_read() * 3 + 2 * self.plan_relative_groups()
        } else {
            self.total_points() * self.horizon * 2
        }
    }
    /// How many frames before a query step that step's answer depends on: the window's
    /// earlier steps (consecutive frames, as training builds its windows), and with
    /// `head_proprio` at least the frame before (its proprio gives the change).
    pub fn history_lookback(&self) -> usize {
        self.window
            .saturating_sub(1)
            .max(usize::from(self.head_proprio))
    }
    /// Horizon steps of the plan summary the head reads (`head_plan_steps`, or all).
    pub fn plan_steps_read(&self) -> usize {
        if self.head_plan_steps.is_empty() {
            self.horizon
        } else {
            self.head_plan_steps.len()
        }
    }
    /// Groups of the plan summary the head reads (`head_plan_read_groups`, or all).
    pub fn plan_groups_read(&self) -> usize {
        if self.head_plan_read_groups.is_empty() {
            self.head_plan_groups.len()
        } else {
            self.head_plan_read_groups.len()
        }
    }
    /// Groups whose centroid the head reads relative to their view's first group
    /// (`head_plan_relative`: every group but the first of each view; 0 without it).
    pub fn plan_relative_groups(&self) -> usize {
        if self.head_plan_relative {
            self.head_plan_groups.len().saturating_sub(self.num_views)
        } else {
            0
        }
    }
    /// `head_plan_groups` as (view, first point within the view, size), in order; empty
    /// without groups. `validate` keeps every group inside one view.
    pub fn plan_group_spans(&self) -> Vec<(usize, usize, usize)> {
        let mut spans = Vec::with_capacity(self.head_plan_groups.len());
        let (mut view, mut start) = (0, 0);
        for &size in &self.head_plan_groups {
            if start >= self.points_of_view(view) {
                (view, start) = (view + 1, 0);
            }
            spans.push((view, start, size));
            start += size;
        }
        spans
    }
    /// Proprio values over all groups.
    pub fn proprio_dim(&self) -> usize {
        self.proprio_dims.iter().sum()
    }
    /// `head_plan_groups` with `head_plan`, each group > 0 and inside one view, covering
    /// every point.
    fn validate_plan_groups(&self) -> Result<()> {
        let groups = &self.head_plan_groups;
        if !self.head_plan {
            return invalid("policy.head_plan_groups needs head_plan".into());
        }
        let mut ends = Vec::new();
        let mut at = 0;
        for &n in groups {
            if n == 0 {
                return invalid("policy.head_plan_groups entries must be > 0".into());
            }
            at += n;
            ends.push(at);
        }
        let mut view_end = 0;
        for n in self.points_per_view() {
            view_end += n;
            if !ends.contains(&view_end) {
                return invalid(format!(
                    "policy.head_plan_groups {groups:?} must cover the views' points {:?} \
                     with groups inside one view",
                    self.points_per_view()
                ));
            }
        }
        if at != self.total_points() {
            return invalid(format!(
                "policy.head_plan_groups {groups:?} sum to {at}, the views have {} points",
                self.total_points()
            ));
        }
        Ok(())
    }
    /// Checks the dimension rules.
    pub fn validate(&self) -> Result<()> {
        if !(1..=4).contains(&self.num_views) {
            return invalid(format!("policy.num_views {} not in 1..=4", self.num_views));
        }
        if !self.view_points.is_empty() && self.view_points.len() != self.num_views {
            return invalid(format!(
                "policy.view_points has {} entries for {} views",
                self.view_points.len(),
                self.num_views
            ));
        }
        if self.points_per_view().contains(&0) {
            return invalid("every view needs at least one query point".into());
        }
        if self.image_size == 0 || !self.image_size.is_multiple_of(16) {
            return invalid(format!(
                "policy.image_size {} must be a positive multiple of 16",
                self.image_size
            ));
        }
        let nonzero = [
            ("horizon", self.horizon),
            ("patch_mid_channels", self.patch_mid_channels),
            ("spatial_width", self.spatial_width),
            ("spatial_heads", self.spatial_heads),
            ("spatial_head_dim", self.spatial_head_dim),
            ("spatial_mlp_dim", self.spatial_mlp_dim),
            ("temporal_width", self.temporal_width),
            ("temporal_heads", self.temporal_heads),
            ("temporal_head_dim", self.temporal_head_dim),
            ("temporal_mlp_dim", self.temporal_mlp_dim),
            ("window", self.window),
            ("head_hidden", self.head_hidden),
            ("action_dim", self.action_dim),
            ("chunk", self.chunk),
            ("task_dim", self.task_dim),
        ];
        for (name, v) in nonzero {
            if v == 0 {
                return invalid(format!("policy.{name} must be > 0"));
            }
        }
        if !self.temporal_width.is_multiple_of(2) {
            return invalid("policy.temporal_width must be even (sin/cos halves)".into());
        }
        if self.spatial_out_dim != self.temporal_width {
            return invalid(format!(
                "policy.spatial_out_dim {} must equal temporal_width {}",
                self.spatial_out_dim, self.temporal_width
            ));
        }
        if self.shared_point_dims >= self.spatial_width {
            return invalid(format!(
                "policy.shared_point_dims {} must be < spatial_width {}",
                self.shared_point_dims, self.spatial_width
            ));
        }
        if self.proprio_dims.contains(&0) {
            return invalid("policy.proprio_dims entries must be > 0".into());
        }
        if self.head_plan
            && (!self.head_proprio
                || self.zero_tracks
                || self.proprio_dim() < PLAN_HIDDEN_POSITION_DIMS)
        {
            return invalid(format!(
                "policy.head_plan needs head_proprio, predicted tracks (not zero_tracks: BC has \
                 no plan) and at least {PLAN_HIDDEN_POSITION_DIMS} proprio values"
            ));
        }
        if (self.head_plan_height || self.head_plan_without_change) && !self.head_plan {
            return invalid(
                "policy.head_plan_height and head_plan_without_change need head_plan".into(),
            );
        }
        if !(self.head_plan_noise.is_finite() && self.head_plan_noise >= 0.0) {
            return invalid(format!(
                "policy.head_plan_noise {} must be a finite std >= 0",
                self.head_plan_noise
            ));
        }
        if self.head_plan_noise > 0.0 && !(self.head_plan && self.head_track_norm) {
            return invalid(
                "policy.head_plan_noise needs head_plan and head_track_norm (the noise is in \
                 standardised units)"
                    .into(),
            );
        }
        if !self.head_plan_groups.is_empty() {
            self.validate_plan_groups()?;
        }
        if self.head_plan_relative && self.head_plan_groups.is_empty() {
            return invalid("policy.head_plan_relative needs head_plan_groups".into());
        }
        if !self.head_plan_steps.is_empty() {
            let steps = &self.head_plan_steps;
            if self.head_plan_groups.is_empty() {
                return invalid("policy.head_plan_steps needs head_plan_groups".into());
            }
            let increasing = steps.windows(2).all(|w| w[0] < w[1]);
            if !increasing || steps[0] == 0 || steps[steps.len() - 1] >= self.horizon {
                return invalid(format!(
                    "policy.head_plan_steps {steps:?} must increase within 1..{} (step 0's \
                     displacement is always zero)",
                    self.horizon
                ));
            }
        }
        if !self.head_plan_read_groups.is_empty() {
            let read = &self.head_plan_read_groups;
            let increasing = read.windows(2).all(|w| w[0] < w[1]);
            if !increasing || read[read.len() - 1] >= self.head_plan_groups.len() {
                return invalid(format!(
                    "policy.head_plan_read_groups {read:?} must increase within 0..{} (the \
                     groups of head_plan_groups {:?})",
                    self.head_plan_groups.len(),
                    self.head_plan_groups
                ));
            }
        }
        if !(0.0..1.0).contains(&self.dropout) || !(0.0..1.0).contains(&self.drop_path) {
            return invalid("policy.dropout and drop_path must be in [0, 1)".into());
        }
        Ok(())
    }
}

fn invalid<T>(reason: String) -> Result<T> {
    Err(ModelError::InvalidConfig { reason })
}

/// Checks that a planner and a policy can run together.
pub fn validate_pair(planner: &PlannerConfig, policy: &PolicyConfig) -> Result<()> {
    planner.validate()?;
    policy.validate()?;
    if planner.horizon != policy.horizon {
        return invalid(format!(
            "planner.horizon {} != policy.horizon {}",
            planner.horizon, policy.horizon
        ));
    }
    if planner.image_size != policy.image_size {
        return invalid(format!(
            "planner.image_size {} != policy.image_size {}",
            planner.image_size, policy.image_size
        ));
    }
    if planner.task_dim != policy.task_dim {
        return invalid(format!(
            "planner.task_dim {} != policy.task_dim {}",
            planner.task_dim, policy.task_dim
        ));
    }
    Ok(())
}

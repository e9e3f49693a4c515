//! Named network sizes. `atm` is the official ATM networks (exact); `samtm-small` is sized for a
//! real-time CPU loop (2 views 128x128, 32 points, T = 16, k = 8).

use serde::{Deserialize, Serialize};

use crate::config::{PlannerConfig, PolicyConfig};
use crate::error::ModelError;

/// A named set of dimensions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Preset {
    /// The official ATM Track Transformer and BCViLTPolicy (k = 1, official key names).
    #[serde(rename = "atm")]
    Atm,
    /// Small networks for a <= 10 ms control step on 2 CPU cores, k = 8.
    #[serde(rename = "samtm-small")]
    SamtmSmall,
}

/// Which of the paper's methods a checkpoint implements (same networks, different inputs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Mask-guided query points (the seed paper).
    Samtm,
    /// Grid query points (ATM).
    Atm,
    /// Behaviour cloning: tracks zeroed, language token on.
    Bc,
}

impl Preset {
    /// Every preset.
    pub const ALL: [Preset; 2] = [Preset::Atm, Preset::SamtmSmall];

    /// The name used in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Atm => "atm",
            Preset::SamtmSmall => "samtm-small",
        }
    }

    /// Planner dimensions.
    pub fn planner(self) -> PlannerConfig {
        match self {
            Preset::Atm => PlannerConfig {
                image_size: 128,
                patch_size: 16,
                num_points: 32,
                horizon: 16,
                track_patch: 4,
                width: 384,
                depth: 8,
                heads: 8,
                head_dim: 48,
                mlp_dim: 1536,
                task_dim: 768,
                dropout: 0.2,
                mask_ratio: 0.5,
            },
            Preset::SamtmSmall => PlannerConfig {
                image_size: 128,
                patch_size: 16,
                num_points: 32,
                horizon: 16,
                track_patch: 16,
                width: 96,
                depth: 3,
                heads: 4,
                head_dim: 24,
                mlp_dim: 192,
                task_dim: 768,
                dropout: 0.1,
                mask_ratio: 0.5,
            },
        }
    }

    /// Policy dimensions for `variant` (BC sets zero_tracks and language_token).
    pub fn policy(self, variant: Variant) -> PolicyConfig {
        let mut p = match self {
            Preset::Atm => PolicyConfig {
                image_size: 128,
                num_views: 2,
                num_points: 32,
                horizon: 16,
                patch_mid_channels: 64,
                spatial_width: 128,
                spatial_depth: 7,
                spatial_heads: 8,
                spatial_head_dim: 120,
                spatial_mlp_dim: 256,
                shared_point_dims: 16,
                spatial_out_dim: 64,
                temporal_width: 64,
                temporal_depth: 4,
                temporal_heads: 6,
                temporal_head_dim: 64,
                temporal_mlp_dim: 256,
                window: 10,
                head_hidden: 1024,
                action_dim: 7,
                chunk: 1,
                proprio_dims: vec![7, 2],
                task_dim: 768,
                zero_tracks: false,
                language_token: false,
                view_points: Vec::new(),
                dropout: 0.1,
                drop_path: 0.1,
                head_proprio: false,
                head_track_norm: false,
                spatial_token_norm: false,
                head_plan: false,
                head_plan_groups: Vec::new(),
                head_plan_height: false,
                head_linear: false,
                head_plan_without_change: false,
                head_plan_noise: 0.0,
                head_plan_steps: Vec::new(),
                head_plan_read_groups: Vec::new(),
                head_plan_relative: false,
            },
            Preset::SamtmSmall => PolicyConfig {
                image_size: 128,
                num_views: 2,
                num_points: 32,
                horizon: 16,
                patch_mid_channels: 8,
                spatial_width: 64,
                spatial_depth: 2,
                spatial_heads: 2,
                spatial_head_dim: 32,
                spatial_mlp_dim: 128,
                shared_point_dims: 8,
                spatial_out_dim: 64,
                temporal_width: 64,
                temporal_depth: 2,
                temporal_heads: 2,
                temporal_head_dim: 32,
                temporal_mlp_dim: 128,
                window: 10,
                head_hidden: 256,
                action_dim: 7,
                chunk: 8,
                proprio_dims: vec![7, 2],
                task_dim: 768,
                zero_tracks: false,
                language_token: false,
                view_points: Vec::new(),
                dropout: 0.1,
                drop_path: 0.1,
                head_proprio: false,
                head_track_norm: false,
                spatial_token_norm: false,
                head_plan: false,
                head_plan_groups: Vec::new(),
                head_plan_height: false,
                head_linear: false,
                head_plan_without_change: false,
                head_plan_noise: 0.0,
                head_plan_steps: Vec::new(),
                head_plan_read_groups: Vec::new(),
                head_plan_relative: false,
            },
        };
        if variant == Variant::Bc {
            p.zero_tracks = true;
            p.language_token = true;
        }
        p
    }
}

impl std::fmt::Display for Preset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Preset {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| ModelError::InvalidConfig {
                reason: format!("unknown preset {s:?} (known: atm, samtm-small)"),
            })
    }
}

impl std::str::FromStr for Variant {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "samtm" => Ok(Variant::Samtm),
            "atm" => Ok(Variant::Atm),
            "bc" => Ok(Variant::Bc),
            _ => Err(ModelError::InvalidConfig {
                reason: format!("unknown variant {s:?} (known: samtm, atm, bc)"),
            }),
        }
    }
}

//! The sampling configuration, stored in checkpoints (`config.json`) and task files.

use serde::{Deserialize, Serialize};

use crate::error::ConfigError;

/// Where query points come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplingMode {
    /// Per-class quotas inside the segmentation masks (SAMTM); views whose role is listed in
    /// [`SamplingConfig::grid_roles`] still use the grid.
    Masks,
    /// The fixed double grid on every view (ATM).
    Grid,
}

/// The role of a camera view (the wire type, so serving needs no conversion).
pub use samtm_shm_schemas::ViewRole;

/// What to do with the quota of a class whose mask is empty in a view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EmptyMaskRule {
    /// Give the quota to the present classes in proportion to their own quotas (largest
    /// remainder, ties to the earlier class); when no class is present, use the grid.
    Redistribute,
    /// Fill the empty class's slots with grid points (label [`crate::GRID_LABEL`]).
    Grid,
}

/// How a class's points are drawn from its mask.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PointDraw {
    /// Independently and uniformly (distinct pixels while the mask has enough).
    #[default]
    Uniform,
    /// Stratified: the mask's pixels in the order of a Hilbert curve over the map, and every
    /// (pixels / points)-th of them from one random offset. The points cover the mask evenly,
    /// so their centroid stays close to the mask's (on PullCubeTool's external view: 0.6, 1.2
    /// and 0.4 px RMS off for gripper, tool and cube, against 2.2, 3.0 and 0.9 px uniformly).
    Spread,
}

/// How many points one class gets in a view.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClassQuota {
    /// Human-readable class name (the text prompt), e.g. `"gripper"`.
    pub name: String,
    /// The class label in the label map (1..=255; 0 is background).
    pub label: u8,
    /// Points drawn from this class's mask.
    pub count: u32,
}

/// Query-point sampling, per view.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SamplingConfig {
    /// Masks (SAMTM) or grid (ATM).
    pub mode: SamplingMode,
    /// Per-class quotas (mask mode); their counts must sum to `points_per_view`.
    #[serde(default)]
    pub quotas: Vec<ClassQuota>,
    /// Points per view, the same for every view and mode.
    pub points_per_view: u32,
    /// View roles that always use the grid (the wrist view in SAMTM).
    #[serde(default)]
    pub grid_roles: Vec<ViewRole>,
    /// The empty-mask rule.
    #[serde(default = "default_empty_rule")]
    pub empty_mask: EmptyMaskRule,
    /// A mask with fewer pixels than this counts as empty (guards against stray pixels).
    #[serde(default = "default_min_pixels")]
    pub min_mask_pixels: u32,
    /// How points are drawn inside a mask.
    #[serde(default)]
    pub draw: PointDraw,
}

fn default_empty_rule() -> EmptyMaskRule {
    EmptyMaskRule::Redistribute
}

fn default_min_pixels() -> u32 {
    1
}

impl SamplingConfig {
    /// The name of the quota whose class is `label` (`None` for the grid's 0 or no quota).
    pub fn quota_name(&self, label: u8) -> Option<&str> {
        self.quotas
            .iter()
            .find(|q| q.label == label)
            .map(|q| q.name.as_str())
    }

    /// PullCubeTool-v1 (paper): 16 gripper, 8 tool, 8 cube points; grid on the wrist view.
    /// Labels follow `integrations/maniskill/tasks/PullCubeTool-v1.json`.
    pub fn pull_cube_tool() -> Self {
        let quota = |name: &str, label: u8, count: u32| ClassQuota {
            name: name.to_owned(),
            label,
            count,
        };
        Self {
            mode: SamplingMode::Masks,
            quotas: vec![
                quota("gripper", 1, 16),
                quota("L-shaped tool", 2, 8),
                quota("cube", 3, 8),
            ],
            points_per_view: 32,
            grid_roles: vec![ViewRole::Wrist],
            empty_mask: EmptyMaskRule::Redistribute,
            min_mask_pixels: 1,
            draw: PointDraw::Uniform,
        }
    }

    /// ATM: the 32-point double grid on every view.
    pub fn atm_grid() -> Self {
        Self {
            mode: SamplingMode::Grid,
            quotas: Vec::new(),
            points_per_view: 32,
            grid_roles: Vec::new(),
            empty_mask: EmptyMaskRule::Redistribute,
            min_mask_pixels: 1,
            draw: PointDraw::Uniform,
        }
    }

    /// Checks the invariants [`crate::Sampler`] relies on.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.points_per_view == 0 {
            return Err(ConfigError::NoPoints);
        }
        if self.min_mask_pixels == 0 {
            return Err(ConfigError::ZeroMinPixels);
        }
        if self.mode == SamplingMode::Grid {
            return Ok(());
        }
        if self.quotas.is_empty() {
            return Err(ConfigError::NoQuotas);
        }
        let mut seen = [false; 256];
        let mut sum: u64 = 0;
        for q in &self.quotas {
            if q.label == 0 {
                return Err(ConfigError::BackgroundLabel {
                    name: q.name.clone(),
                });
            }
            if seen[usize::from(q.label)] {
                return Err(ConfigError::DuplicateLabel { label: q.label });
            }
            seen[usize::from(q.label)] = true;
            sum += u64::from(q.count);
        }
        if sum != u64::from(self.points_per_view) {
            return Err(ConfigError::QuotaSum {
                sum,
                points_per_view: self.points_per_view,
            });
        }
        Ok(())
    }

    /// Whether a view with this role samples the grid.
    pub fn uses_grid(&self, role: ViewRole) -> bool {
        self.mode == SamplingMode::Grid || self.grid_roles.contains(&role)
    }
}

#[cfg(test)]
mod tests {
    use super::SamplingConfig;

    #[test]
    fn quota_names_by_label() {
        let cfg = SamplingConfig::pull_cube_tool();
        assert_eq!(cfg.quota_name(1), Some("gripper"));
        assert_eq!(cfg.quota_name(3), Some("cube"));
        assert_eq!(cfg.quota_name(0), None);
        assert_eq!(cfg.quota_name(9), None);
    }
}

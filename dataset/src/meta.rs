//! The JSON metadata of an episode (`__metadata__["meta"]`).

use std::collections::BTreeMap;

use samtm_sampler::ViewRole;
use serde::{Deserialize, Serialize};

/// `__metadata__["format"]`.
pub const FORMAT_NAME: &str = "samtm-episode";
/// `__metadata__["version"]`; readers reject other versions.
pub const FORMAT_VERSION: u32 = 1;

/// One camera view.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewMeta {
    /// Name used in tensor names (`obs/<name>/rgb`); `[A-Za-z0-9_-]+`.
    pub name: String,
    /// External or wrist.
    pub role: ViewRole,
    /// Image width W in pixels.
    pub width: usize,
    /// Image height H in pixels.
    pub height: usize,
}

/// One segmentation class.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClassMeta {
    /// Label in `obs/<view>/seg` and `tracks/<view>/class`, 1..=255.
    pub label: u8,
    /// Short name, e.g. `"tool"`.
    pub name: String,
    /// Text prompt that selects the class, e.g. `"L-shaped tool"`.
    pub prompt: String,
}

/// The action space of action-labelled episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActionSpace {
    /// Simulator control mode, e.g. `"pd_ee_delta_pose"`.
    pub control_mode: String,
    /// One name per action dimension.
    pub names: Vec<String>,
    /// Lower bounds, one per dimension.
    pub low: Vec<f32>,
    /// Upper bounds, one per dimension.
    pub high: Vec<f32>,
}

/// Everything about an episode that is not a tensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Task id, e.g. `"PullCubeTool-v1"`.
    pub task: String,
    /// Natural-language instruction.
    pub instruction: String,
    /// Environment seed of the episode.
    pub seed: u64,
    /// Control frequency (steps per second).
    pub control_hz: f32,
    /// Views in a fixed order.
    pub views: Vec<ViewMeta>,
    /// The class table.
    pub classes: Vec<ClassMeta>,
    /// One name per proprio dimension.
    pub proprio_names: Vec<String>,
    /// Present exactly when the `actions` tensor is.
    pub action_space: Option<ActionSpace>,
    /// Whether the episode solved the task.
    pub success: bool,
    /// T, the number of steps (every per-step tensor has T rows).
    pub num_steps: usize,
    /// Who wrote it, e.g. `"maniskill3-motionplanner"` or `"synthetic"`.
    pub source: String,
    /// Free-form extras (camera parameters, timings); ignored by the reader.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl EpisodeMeta {
    /// The class with this label.
    pub fn class(&self, label: u8) -> Option<&ClassMeta> {
        self.classes.iter().find(|c| c.label == label)
    }

    /// The label of the class with this name or prompt.
    pub fn label_of(&self, name_or_prompt: &str) -> Option<u8> {
        self.classes
            .iter()
            .find(|c| c.name == name_or_prompt || c.prompt == name_or_prompt)
            .map(|c| c.label)
    }

    /// Index of the view with this name.
    pub fn view_index(&self, name: &str) -> Option<usize> {
        self.views.iter().position(|v| v.name == name)
    }
}

//! Tensor and metadata key names of the episode format.

/// `__metadata__` key holding the format name ([`crate::FORMAT_NAME`]).
pub const META_FORMAT: &str = "format";
/// `__metadata__` key holding the format version (decimal string).
pub const META_VERSION: &str = "version";
/// `__metadata__` key holding the JSON [`crate::EpisodeMeta`].
pub const META_JSON: &str = "meta";

/// `proprio`: f32 (T, D).
pub const PROPRIO: &str = "proprio";
/// `actions`: f32 (T, A), absent in action-free episodes.
pub const ACTIONS: &str = "actions";
/// `task_embedding`: f32 (E), optional.
pub const TASK_EMBEDDING: &str = "task_embedding";

/// `obs/<view>/rgb`: u8 (T, H, W, 3).
pub fn rgb(view: &str) -> String {
    format!("obs/{view}/rgb")
}

/// `obs/<view>/seg`: u8 (T, H, W) class labels, 0 = background.
pub fn seg(view: &str) -> String {
    format!("obs/{view}/seg")
}

/// `tracks/<view>/points`: f32 (T, P, 2) normalised (x / W, y / H).
pub fn track_points(view: &str) -> String {
    format!("tracks/{view}/points")
}

/// `tracks/<view>/visible`: u8 (T, P), 0 or 1.
pub fn track_visible(view: &str) -> String {
    format!("tracks/{view}/visible")
}

/// `tracks/<view>/class`: u8 (P), labels from the class table.
pub fn track_class(view: &str) -> String {
    format!("tracks/{view}/class")
}

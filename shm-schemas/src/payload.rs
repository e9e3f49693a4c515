//! Slice layouts: where each part of a request or response lives in its `[u8]` slice.
//! Request: for each view its RGB8 image then its optional class-label map, then proprio
//! (4-byte aligned, little-endian f32), then the task bytes. Response: action, chunk, tracks,
//! query points, all little-endian f32.

use crate::client_to_service::{NO_SEGMENTATION, TASK_EMBEDDING, TASK_NONE, TASK_TEXT};
use crate::{
    RequestHeader, ResponseHeader, ViewDesc, ViewRole, MAX_ACTION_DIM, MAX_CHUNK, MAX_HEIGHT,
    MAX_PROPRIO, MAX_TASK_BYTES, MAX_TRACK_LEN, MAX_TRACK_POINTS, MAX_VIEWS, MAX_WIDTH,
};

/// Shape of one view a client sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ViewSpec {
    /// Camera role.
    pub role: ViewRole,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Whether a class-label map follows the image.
    pub has_segmentation: bool,
}

/// Task conditioning a client sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TaskSpec {
    /// None.
    None,
    /// An f32 embedding of this many values.
    Embedding(usize),
    /// UTF-8 text of this many bytes.
    Text(usize),
}

/// Why a request or response shape breaks the protocol limits.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LayoutError {
    /// 1 to `MAX_VIEWS` views.
    #[error("{0} views; 1 to {MAX_VIEWS} are allowed")]
    ViewCount(usize),
    /// A view's size is zero or above `MAX_WIDTH` x `MAX_HEIGHT`.
    #[error("view {index} is {width}x{height}; 1x1 to {MAX_WIDTH}x{MAX_HEIGHT} are allowed")]
    ViewSize {
        /// View index.
        index: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// More than `MAX_PROPRIO` proprio values.
    #[error("{0} proprio values; at most {MAX_PROPRIO} are allowed")]
    Proprio(usize),
    /// More than `MAX_TASK_BYTES` task bytes.
    #[error("{0} task bytes; at most {MAX_TASK_BYTES} are allowed")]
    Task(usize),
    /// A response shape above the limits.
    #[error("response shape {0} exceeds the protocol limits")]
    Response(&'static str),
}

/// Byte offsets of one request's parts; `total_len` is the slice length to loan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestLayout {
    /// View descriptors ready for the header.
    pub views: [ViewDesc; MAX_VIEWS],
    /// Number of views.
    pub num_views: usize,
    /// Offset of proprio.
    pub proprio_offset: usize,
    /// Number of proprio values.
    pub proprio_len: usize,
    /// Offset of the task bytes.
    pub task_offset: usize,
    /// Task kind (`TASK_*`).
    pub task_kind: u32,
    /// Number of task bytes.
    pub task_len: usize,
    /// Slice length.
    pub total_len: usize,
}

impl RequestLayout {
    /// Plans the slice for these views, proprio length and task.
    pub fn plan(
        views: &[ViewSpec],
        proprio_len: usize,
        task: TaskSpec,
    ) -> Result<Self, LayoutError> {
        if views.is_empty() || views.len() > MAX_VIEWS {
            return Err(LayoutError::ViewCount(views.len()));
        }
        if proprio_len > MAX_PROPRIO {
            return Err(LayoutError::Proprio(proprio_len));
        }
        let (task_kind, task_len) = match task {
            TaskSpec::None => (TASK_NONE, 0),
            TaskSpec::Embedding(n) => (TASK_EMBEDDING, n * 4),
            TaskSpec::Text(n) => (TASK_TEXT, n),
        };
        if task_len > MAX_TASK_BYTES {
            return Err(LayoutError::Task(task_len));
        }
        let mut descs = [ViewDesc::default(); MAX_VIEWS];
        let mut offset = 0usize;
        for (index, (spec, desc)) in views.iter().zip(descs.iter_mut()).enumerate() {
            if spec.width == 0
                || spec.height == 0
                || spec.width > MAX_WIDTH
                || spec.height > MAX_HEIGHT
            {
                return Err(LayoutError::ViewSize {
                    index,
                    width: spec.width,
                    height: spec.height,
                });
            }
            let pixels = spec.width as usize * spec.height as usize;
            desc.role = spec.role as u32;
            desc.width = spec.width;
            desc.height = spec.height;
            desc.image_offset = offset as u32;
            offset += pixels * 3;
            desc.seg_offset = if spec.has_segmentation {
                let at = offset as u32;
                offset += pixels;
                at
            } else {
                NO_SEGMENTATION
            };
        }
        let proprio_offset = offset.next_multiple_of(4);
        let task_offset = proprio_offset + proprio_len * 4;
        Ok(Self {
            views: descs,
            num_views: views.len(),
            proprio_offset,
            proprio_len,
            task_offset,
            task_kind,
            task_len,
            total_len: task_offset + task_len,
        })
    }

    /// Writes the layout's fields into a request header.
    pub fn fill_header(&self, header: &mut RequestHeader) {
        header.views = self.views;
        header.num_views = self.num_views as u32;
        header.proprio_offset = self.proprio_offset as u32;
        header.proprio_len = self.proprio_len as u32;
        header.task_kind = self.task_kind;
        header.task_offset = self.task_offset as u32;
        header.task_len = self.task_len as u32;
    }
}

/// Byte offsets of a step response's parts.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResponseLayout {
    /// Action dimension.
    pub action_dim: usize,
    /// Chunk rows.
    pub chunk_len: usize,
    /// Views with tracks (0 when none are sent).
    pub track_views: usize,
    /// Points per view.
    pub track_points: usize,
    /// Steps per track.
    pub track_len: usize,
    /// Offset of the action.
    pub action_offset: usize,
    /// Offset of the chunk.
    pub chunk_offset: usize,
    /// Offset of the tracks.
    pub tracks_offset: usize,
    /// Offset of the query points.
    pub query_points_offset: usize,
    /// Slice length.
    pub total_len: usize,
}

impl ResponseLayout {
    /// Plans a step response.
    pub fn plan(
        action_dim: usize,
        chunk_len: usize,
        track_views: usize,
        track_points: usize,
        track_len: usize,
    ) -> Result<Self, LayoutError> {
        if action_dim == 0 || action_dim > MAX_ACTION_DIM {
            return Err(LayoutError::Response("action_dim"));
        }
        if chunk_len == 0 || chunk_len > MAX_CHUNK {
            return Err(LayoutError::Response("chunk_len"));
        }
        if track_views > MAX_VIEWS || track_points > MAX_TRACK_POINTS || track_len > MAX_TRACK_LEN {
            return Err(LayoutError::Response("tracks"));
        }
        let action_offset = 0;
        let chunk_offset = action_offset + action_dim * 4;
        let tracks_offset = chunk_offset + chunk_len * action_dim * 4;
        let query_points_offset = tracks_offset + track_views * track_points * track_len * 2 * 4;
        let total_len = query_points_offset + track_views * track_points * 2 * 4;
        Ok(Self {
            action_dim,
            chunk_len,
            track_views,
            track_points,
            track_len,
            action_offset,
            chunk_offset,
            tracks_offset,
            query_points_offset,
            total_len,
        })
    }

    /// Writes the layout's fields into a response header.
    pub fn fill_header(&self, header: &mut ResponseHeader) {
        header.action_dim = self.action_dim as u32;
        header.chunk_len = self.chunk_len as u32;
        header.action_offset = self.action_offset as u32;
        header.chunk_offset = self.chunk_offset as u32;
        header.track_views = self.track_views as u32;
        header.track_points = self.track_points as u32;
        header.track_len = self.track_len as u32;
        header.tracks_offset = self.tracks_offset as u32;
        header.query_points_offset = self.query_points_offset as u32;
    }
}

/// Writes `values` as little-endian f32 at `offset`; `None` when `out` is too short.
pub fn write_f32s(out: &mut [u8], offset: usize, values: &[f32]) -> Option<()> {
    let end = offset.checked_add(values.len().checked_mul(4)?)?;
    let dst = out.get_mut(offset..end)?;
    for (chunk, v) in dst.chunks_exact_mut(4).zip(values) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    Some(())
}

/// Reads `count` little-endian f32 at `offset`; `None` when out of bounds.
pub fn read_f32s(bytes: &[u8], offset: usize, count: usize, out: &mut Vec<f32>) -> Option<()> {
    let end = offset.checked_add(count.checked_mul(4)?)?;
    let src = bytes.get(offset..end)?;
    out.clear();
    out.extend(
        src.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
    Some(())
}

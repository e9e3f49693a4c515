//! Service-side validation: turns a received header + slice into borrowed views into shared
//! memory, or a typed error. Never panics and never copies the payload.

use crate::client_to_service::{
    FLAG_EPISODE_START, NO_SEGMENTATION, TASK_EMBEDDING, TASK_NONE, TASK_TEXT,
};
use crate::{
    RequestHeader, RequestKind, Status, ViewRole, MAX_HEIGHT, MAX_PROPRIO, MAX_TASK_BYTES,
    MAX_VIEWS, MAX_WIDTH, PROTOCOL_VERSION,
};

/// Why a request was refused before it reached a session.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ValidationError {
    /// Header version differs from `PROTOCOL_VERSION`.
    #[error("protocol version {got}, service speaks {PROTOCOL_VERSION}")]
    Version {
        /// The request's version.
        got: u32,
    },
    /// Unknown `kind`.
    #[error("unknown request kind {0}")]
    Kind(u32),
    /// Zero or more than `MAX_VIEWS` views.
    #[error("{0} views; 1 to {MAX_VIEWS} are allowed")]
    ViewCount(u32),
    /// A view's role is unknown.
    #[error("view {0}: unknown role {1}")]
    Role(usize, u32),
    /// A view's size is out of bounds.
    #[error("view {index}: size {width}x{height} outside 1x1..{MAX_WIDTH}x{MAX_HEIGHT}")]
    ViewSize {
        /// View index.
        index: usize,
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A part's byte range is outside the slice.
    #[error("{part} bytes {offset}..+{len} outside the {slice_len}-byte slice")]
    OutOfBounds {
        /// Which part.
        part: &'static str,
        /// Offset.
        offset: u32,
        /// Length.
        len: usize,
        /// Slice length.
        slice_len: usize,
    },
    /// Too many proprio values.
    #[error("{0} proprio values; at most {MAX_PROPRIO}")]
    Proprio(u32),
    /// Bad task kind or length.
    #[error("task kind {kind} with {len} bytes is invalid (at most {MAX_TASK_BYTES})")]
    Task {
        /// Kind.
        kind: u32,
        /// Length.
        len: u32,
    },
    /// Proprio or the embedding contains NaN or infinity.
    #[error("{0} contains a non-finite value")]
    NonFinite(&'static str),
}

impl ValidationError {
    /// The response status for this error.
    pub fn status(&self) -> Status {
        match self {
            Self::Version { .. } => Status::VersionMismatch,
            _ => Status::InvalidInput,
        }
    }
}

/// One validated view, borrowing shared memory.
#[derive(Debug, Clone, Copy)]
pub struct ViewRef<'a> {
    /// Role.
    pub role: ViewRole,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
    /// RGB8 pixels, `width * height * 3` bytes.
    pub rgb: &'a [u8],
    /// Class labels, `width * height` bytes.
    pub segmentation: Option<&'a [u8]>,
}

/// Task conditioning, borrowing shared memory.
#[derive(Debug, Clone, Copy)]
pub enum TaskRef<'a> {
    /// None.
    None,
    /// Little-endian f32 bytes.
    Embedding(&'a [u8]),
    /// UTF-8 text bytes (not checked).
    Text(&'a [u8]),
}

/// A validated step request.
#[derive(Debug, Clone, Copy)]
pub struct StepRef<'a> {
    /// The header.
    pub header: &'a RequestHeader,
    /// Views; the first `num_views` are `Some`.
    pub views: [Option<ViewRef<'a>>; MAX_VIEWS],
    /// Number of views.
    pub num_views: usize,
    /// Proprio as little-endian f32 bytes.
    pub proprio: &'a [u8],
    /// Task.
    pub task: TaskRef<'a>,
}

impl<'a> StepRef<'a> {
    /// Whether this step starts an episode.
    pub fn episode_start(&self) -> bool {
        self.header.flags & FLAG_EPISODE_START != 0
    }

    /// Iterates the views.
    pub fn views(&self) -> impl Iterator<Item = &ViewRef<'a>> {
        self.views.iter().flatten()
    }

    /// Proprio value `i` (the caller keeps `i < proprio_len()`); 0.0 when out of range.
    pub fn proprio_at(&self, i: usize) -> f32 {
        match self.proprio.get(i * 4..i * 4 + 4) {
            Some(c) => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            None => 0.0,
        }
    }

    /// Number of proprio values.
    pub fn proprio_len(&self) -> usize {
        self.proprio.len() / 4
    }
}

/// Checks version and kind only (health and end-session requests carry no data).
pub fn kind(header: &RequestHeader) -> Result<RequestKind, ValidationError> {
    if header.protocol_version != PROTOCOL_VERSION {
        return Err(ValidationError::Version {
            got: header.protocol_version,
        });
    }
    RequestKind::from_u32(header.kind).ok_or(ValidationError::Kind(header.kind))
}

fn range<'a>(
    slice: &'a [u8],
    part: &'static str,
    offset: u32,
    len: usize,
) -> Result<&'a [u8], ValidationError> {
    let err = || ValidationError::OutOfBounds {
        part,
        offset,
        len,
        slice_len: slice.len(),
    };
    let start = offset as usize;
    let end = start.checked_add(len).ok_or_else(err)?;
    slice.get(start..end).ok_or_else(err)
}

fn all_finite(bytes: &[u8]) -> bool {
    bytes
        .chunks_exact(4)
        .all(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
}

/// Validates a step request against its slice.
pub fn step<'a>(
    header: &'a RequestHeader,
    slice: &'a [u8],
) -> Result<StepRef<'a>, ValidationError> {
    let n = header.num_views;
    if n == 0 || n as usize > MAX_VIEWS {
        return Err(ValidationError::ViewCount(n));
    }
    let mut views = [None; MAX_VIEWS];
    for (index, (desc, out)) in header
        .views
        .iter()
        .zip(views.iter_mut())
        .take(n as usize)
        .enumerate()
    {
        let role = ViewRole::from_u32(desc.role).ok_or(ValidationError::Role(index, desc.role))?;
        let (width, height) = (desc.width, desc.height);
        if width == 0 || height == 0 || width > MAX_WIDTH || height > MAX_HEIGHT {
            return Err(ValidationError::ViewSize {
                index,
                width,
                height,
            });
        }
        let pixels = width as usize * height as usize;
        let rgb = range(slice, "image", desc.image_offset, pixels * 3)?;
        let segmentation = if desc.seg_offset == NO_SEGMENTATION {
            None
        } else {
            Some(range(slice, "segmentation", desc.seg_offset, pixels)?)
        };
        *out = Some(ViewRef {
            role,
            width,
            height,
            rgb,
            segmentation,
        });
    }
    if header.proprio_len as usize > MAX_PROPRIO {
        return Err(ValidationError::Proprio(header.proprio_len));
    }
    let proprio = range(
        slice,
        "proprio",
        header.proprio_offset,
        header.proprio_len as usize * 4,
    )?;
    if !all_finite(proprio) {
        return Err(ValidationError::NonFinite("proprio"));
    }
    let task_err = ValidationError::Task {
        kind: header.task_kind,
        len: header.task_len,
    };
    if header.task_len as usize > MAX_TASK_BYTES {
        return Err(task_err);
    }
    let task = match header.task_kind {
        TASK_NONE => TaskRef::None,
        TASK_EMBEDDING if header.task_len.is_multiple_of(4) => {
            let bytes = range(slice, "task", header.task_offset, header.task_len as usize)?;
            if !all_finite(bytes) {
                return Err(ValidationError::NonFinite("task embedding"));
            }
            TaskRef::Embedding(bytes)
        }
        TASK_TEXT => TaskRef::Text(range(
            slice,
            "task",
            header.task_offset,
            header.task_len as usize,
        )?),
        _ => return Err(task_err),
    };
    Ok(StepRef {
        header,
        views,
        num_views: n as usize,
        proprio,
        task,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::payload::{RequestLayout, TaskSpec, ViewSpec};

    fn request(views: &[ViewSpec], proprio: usize) -> (RequestHeader, Vec<u8>) {
        let layout = RequestLayout::plan(views, proprio, TaskSpec::Embedding(4)).unwrap();
        let mut header = RequestHeader::default();
        layout.fill_header(&mut header);
        let mut slice = vec![0u8; layout.total_len];
        for (i, v) in slice[layout.proprio_offset..layout.proprio_offset + proprio * 4]
            .chunks_exact_mut(4)
            .enumerate()
        {
            v.copy_from_slice(&(i as f32).to_le_bytes());
        }
        (header, slice)
    }

    const EXT: ViewSpec = ViewSpec {
        role: ViewRole::External,
        width: 64,
        height: 48,
        has_segmentation: true,
    };
    const WRIST: ViewSpec = ViewSpec {
        role: ViewRole::Wrist,
        width: 32,
        height: 32,
        has_segmentation: false,
    };

    #[test]
    fn planned_requests_validate_and_borrow_the_slice() {
        let (header, slice) = request(&[EXT, WRIST], 9);
        assert_eq!(slice.len(), 64 * 48 * 4 + 32 * 32 * 3 + 9 * 4 + 16);
        let step = step(&header, &slice).unwrap();
        assert_eq!(step.num_views, 2);
        let v: Vec<_> = step.views().collect();
        assert_eq!(
            (v[0].rgb.len(), v[0].segmentation.map(<[u8]>::len)),
            (64 * 48 * 3, Some(64 * 48))
        );
        assert!(v[1].segmentation.is_none());
        assert_eq!(step.proprio_len(), 9);
        assert_eq!(step.proprio_at(8), 8.0);
        assert_eq!(step.proprio_at(99), 0.0);
    }

    #[test]
    fn malformed_requests_are_typed_errors() {
        let (header, slice) = request(&[EXT], 4);
        assert!(matches!(
            step(&header, &slice[..slice.len() - 1]),
            Err(ValidationError::OutOfBounds { .. })
        ));
        let mut h = header;
        h.views[0].image_offset = u32::MAX - 2;
        assert!(matches!(
            step(&h, &slice),
            Err(ValidationError::OutOfBounds { part: "image", .. })
        ));
        let mut h = header;
        h.num_views = 5;
        assert_eq!(step(&h, &slice).unwrap_err(), ValidationError::ViewCount(5));
        let mut h = header;
        h.views[0].role = 9;
        assert_eq!(step(&h, &slice).unwrap_err(), ValidationError::Role(0, 9));
        let mut h = header;
        h.views[0].width = 641;
        assert!(matches!(
            step(&h, &slice),
            Err(ValidationError::ViewSize { .. })
        ));
        let mut h = header;
        h.protocol_version = 99;
        assert_eq!(kind(&h).unwrap_err().status(), Status::VersionMismatch);
        let mut bad = slice.clone();
        let at = header.proprio_offset as usize;
        bad[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            step(&header, &bad).unwrap_err(),
            ValidationError::NonFinite("proprio")
        );
        let mut h = header;
        h.task_kind = 7;
        assert!(matches!(
            step(&h, &slice),
            Err(ValidationError::Task { .. })
        ));
    }

    #[test]
    fn layout_limits_are_enforced() {
        assert!(RequestLayout::plan(&[], 0, TaskSpec::None).is_err());
        assert!(RequestLayout::plan(&[EXT; 5], 0, TaskSpec::None).is_err());
        assert!(RequestLayout::plan(&[EXT], 65, TaskSpec::None).is_err());
        assert!(RequestLayout::plan(&[EXT], 0, TaskSpec::Text(5000)).is_err());
    }
}

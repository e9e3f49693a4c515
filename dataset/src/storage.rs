//! The mapped file and typed zero-copy access to its tensors.

use std::fs::File;
use std::ops::Range;
use std::path::Path;

use memmap2::Mmap;

/// The bytes of an episode file: memory-mapped.
#[derive(Debug)]
pub(crate) struct Bytes {
    map: Mmap,
}

impl Bytes {
    pub(crate) fn map(path: &Path) -> std::io::Result<Self> {
        let file = File::open(path)?;
        // SAFETY: episode files are written to a temporary name and renamed into place, so a
        // file is never modified after it is visible under its final name; the mapping is
        // read-only and outlives every slice handed out (slices borrow `self`).
        #[allow(unsafe_code)]
        let map = unsafe { Mmap::map(&file)? };
        Ok(Self { map })
    }

    pub(crate) fn all(&self) -> &[u8] {
        &self.map
    }
}

/// An f32 tensor: a range of the mapped file when aligned (always, for files written by the
/// safetensors library, which puts 4-byte dtypes first after an 8-aligned header), else a copy.
#[derive(Debug)]
pub(crate) enum F32Data {
    Mapped(Range<usize>),
    Owned(Vec<f32>),
}

impl F32Data {
    /// `bytes` is the tensor's little-endian data at `range` of the file.
    pub(crate) fn new(all: &[u8], range: Range<usize>) -> Self {
        let bytes = &all[range.clone()];
        if cfg!(target_endian = "little") && bytemuck::try_cast_slice::<u8, f32>(bytes).is_ok() {
            return Self::Mapped(range);
        }
        Self::Owned(
            bytes
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    }

    pub(crate) fn get<'a>(&'a self, all: &'a [u8]) -> &'a [f32] {
        match self {
            // Alignment and length were checked in `new`; the file does not change.
            Self::Mapped(r) => bytemuck::try_cast_slice(&all[r.clone()]).unwrap_or(&[]),
            Self::Owned(v) => v,
        }
    }
}

//! A borrowed per-pixel class-label map.

use crate::error::SampleError;

/// Row-major `H x W` class labels (u8, 0 = background), borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub struct LabelMap<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
}

impl<'a> LabelMap<'a> {
    /// Wraps `data` (`height * width` labels, row-major).
    pub fn new(data: &'a [u8], width: usize, height: usize) -> Result<Self, SampleError> {
        if width == 0 || height == 0 {
            return Err(SampleError::EmptyLabelMap { width, height });
        }
        let pixels = width
            .checked_mul(height)
            .ok_or(SampleError::LabelMapTooLarge { width, height })?;
        if u32::try_from(pixels).is_err() {
            return Err(SampleError::LabelMapTooLarge { width, height });
        }
        if data.len() != pixels {
            return Err(SampleError::LabelMapSize {
                len: data.len(),
                width,
                height,
            });
        }
        Ok(Self {
            data,
            width,
            height,
        })
    }

    /// Labels, row-major.
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The label at column `x`, row `y` (None outside).
    pub fn get(&self, x: usize, y: usize) -> Option<u8> {
        if x >= self.width || y >= self.height {
            return None;
        }
        self.data.get(y * self.width + x).copied()
    }
}

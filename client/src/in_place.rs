//! Zero-copy steps: the caller writes its views straight into the loaned shared-memory request
//! (`Client::loan_step`), so not even the one copy of `Client::step` remains.

use std::mem::MaybeUninit;
use std::time::Instant;

use samtm_shm_schemas::client_to_service::{
    ViewDesc, NO_SEGMENTATION, TASK_EMBEDDING, TASK_NONE, TASK_TEXT,
};
use samtm_shm_schemas::payload::{write_f32s, RequestLayout, TaskSpec, ViewSpec};

use crate::client::{Client, LoanedRequest};
use crate::error::StepError;
use crate::observation::Task;
use crate::result::StepResult;

/// The shape of a step to be filled in place.
#[derive(Debug, Clone, Copy)]
pub struct StepShape<'a> {
    /// 1 to 4 views (role, size, whether a segmentation map follows the image).
    pub views: &'a [ViewSpec],
    /// Proprio values.
    pub proprio_len: usize,
    /// Task shape.
    pub task: TaskSpec,
    /// Ask for the predicted tracks and query points.
    pub want_tracks: bool,
}

/// A step request loaned in shared memory. The view regions hold whatever an earlier request
/// of this client left there (or zeros): write every view's pixels before `send`. Proprio and
/// task start zeroed. Dropping the loan without sending releases it; the step is not counted.
pub struct StepLoan<'c> {
    client: &'c mut Client,
    request: LoanedRequest,
    layout: RequestLayout,
    /// Where the round trip is measured from (`Client::step_into` sets its own start).
    pub(crate) started: Instant,
}

impl std::fmt::Debug for StepLoan<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StepLoan")
            .field("views", &self.layout.num_views)
            .field("bytes", &self.layout.total_len)
            .finish()
    }
}

impl<'c> StepLoan<'c> {
    pub(crate) fn new(
        client: &'c mut Client,
        request: LoanedRequest,
        layout: RequestLayout,
    ) -> Self {
        Self {
            client,
            request,
            layout,
            started: Instant::now(),
        }
    }

    /// Number of views.
    pub fn num_views(&self) -> usize {
        self.layout.num_views
    }

    /// View `view`'s RGB8 pixels, row-major, `width * height * 3` bytes, in shared memory.
    pub fn rgb_mut(&mut self, view: usize) -> Result<&mut [u8], StepError> {
        let desc = self.view(view)?;
        let (at, len) = (desc.image_offset as usize, pixels(&desc) * 3);
        Ok(&mut self.request.payload_mut()[at..at + len])
    }

    /// View `view`'s class labels (`width * height` bytes), if its shape has a segmentation map.
    pub fn segmentation_mut(&mut self, view: usize) -> Result<Option<&mut [u8]>, StepError> {
        let desc = self.view(view)?;
        if desc.seg_offset == NO_SEGMENTATION {
            return Ok(None);
        }
        let (at, len) = (desc.seg_offset as usize, pixels(&desc));
        Ok(Some(&mut self.request.payload_mut()[at..at + len]))
    }

    /// Writes the proprioception (exactly the shape's `proprio_len` values).
    pub fn set_proprio(&mut self, proprio: &[f32]) -> Result<(), StepError> {
        if proprio.len() != self.layout.proprio_len {
            return Err(StepError::InvalidInput(format!(
                "{} proprio values for a shape of {}",
                proprio.len(),
                self.layout.proprio_len
            )));
        }
        write_f32s(
            self.request.payload_mut(),
            self.layout.proprio_offset,
            proprio,
        )
        .ok_or_else(outside_the_loan)
    }

    /// Writes the task (of the shape's kind and length).
    pub fn set_task(&mut self, task: Task<'_>) -> Result<(), StepError> {
        let fits = match (task, self.layout.task_kind) {
            (Task::None, k) => k == TASK_NONE,
            (Task::Embedding(e), k) => k == TASK_EMBEDDING && e.len() * 4 == self.layout.task_len,
            (Task::Text(t), k) => k == TASK_TEXT && t.len() == self.layout.task_len,
        };
        if !fits {
            return Err(StepError::InvalidInput(
                "the task differs from the loan's shape".to_owned(),
            ));
        }
        let (at, buf) = (self.layout.task_offset, self.request.payload_mut());
        match task {
            Task::None => Some(()),
            Task::Embedding(e) => write_f32s(buf, at, e),
            Task::Text(t) => buf
                .get_mut(at..at + t.len())
                .map(|d| d.copy_from_slice(t.as_bytes())),
        }
        .ok_or_else(outside_the_loan)
    }

    /// Sends the request and waits for the served action (like `Client::step_into`).
    pub fn send(self, out: &mut StepResult) -> Result<(), StepError> {
        let Self {
            client,
            request,
            started,
            ..
        } = self;
        client.send_loan(request, out, started)
    }

    fn view(&self, view: usize) -> Result<ViewDesc, StepError> {
        self.layout.views[..self.layout.num_views]
            .get(view)
            .copied()
            .ok_or_else(|| {
                StepError::InvalidInput(format!(
                    "view {view} of a {}-view loan",
                    self.layout.num_views
                ))
            })
    }
}

/// The layout placed something outside the loaned slice (a bug, never the caller's input).
fn outside_the_loan() -> StepError {
    StepError::Protocol("request layout exceeds the loaned slice".to_owned())
}

fn pixels(desc: &ViewDesc) -> usize {
    desc.width as usize * desc.height as usize
}

/// Zeroes every byte of the slice outside the views' image and segmentation regions (padding,
/// proprio, task), which a `StepLoan` then fills or leaves zero.
pub(crate) fn zero_outside_views(buf: &mut [MaybeUninit<u8>], layout: &RequestLayout) {
    let mut cursor = 0usize;
    let mut skip = |buf: &mut [MaybeUninit<u8>], at: usize, len: usize| {
        for gap in &mut buf[cursor..at] {
            gap.write(0);
        }
        cursor = at + len;
    };
    for desc in &layout.views[..layout.num_views] {
        skip(buf, desc.image_offset as usize, pixels(desc) * 3);
        if desc.seg_offset != NO_SEGMENTATION {
            skip(buf, desc.seg_offset as usize, pixels(desc));
        }
    }
    skip(buf, layout.total_len, 0);
}

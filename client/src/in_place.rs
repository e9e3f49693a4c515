//! Zero-copy steps: the caller writes its views straight into the loaned shared-memory request
//! (`Client::loan_step`), so not even the one copy of `Client::step` remains.

use std::time::Instant;

use samtm_shm_schemas::client_to_service::NO_SEGMENTATION;
use samtm_shm_schemas::payload::{RequestLayout, TaskSpec, ViewSpec};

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
    started: Instant,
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
        let at = self.layout.proprio_offset;
        write_f32s(&mut self.request.payload_mut()[at..], proprio);
        Ok(())
    }

    /// Writes the task (of the shape's kind and length).
    pub fn set_task(&mut self, task: Task<'_>) -> Result<(), StepError> {
        let fits = match (task, self.layout.task_kind) {
            (Task::None, k) => k == samtm_shm_schemas::client_to_service::TASK_NONE,
            (Task::Embedding(e), k) => {
                k == samtm_shm_schemas::client_to_service::TASK_EMBEDDING
                    && e.len() * 4 == self.layout.task_len
            }
            (Task::Text(t), k) => {
                k == samtm_shm_schemas::client_to_service::TASK_TEXT
                    && t.len() == self.layout.task_len
            }
        };
        if !fits {
            return Err(StepError::InvalidInput(
                "the task differs from the loan's shape".to_owned(),
            ));
        }
        let at = self.layout.task_offset;
        let buf = &mut self.request.payload_mut()[at..];
        match task {
            Task::None => {}
            Task::Embedding(e) => write_f32s(buf, e),
            Task::Text(t) => buf[..t.len()].copy_from_slice(t.as_bytes()),
        }
        Ok(())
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

    fn view(
        &self,
        view: usize,
    ) -> Result<samtm_shm_schemas::client_to_service::ViewDesc, StepError> {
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

fn pixels(desc: &samtm_shm_schemas::client_to_service::ViewDesc) -> usize {
    desc.width as usize * desc.height as usize
}

fn write_f32s(buf: &mut [u8], values: &[f32]) {
    for (chunk, v) in buf.chunks_exact_mut(4).zip(values) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
}

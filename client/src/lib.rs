//! samtm-client: the blocking Rust client of `samtm-service`.
//!
//! ```no_run
//! use samtm_client::{Client, ClientConfig, Observation, View};
//! use samtm_shm_schemas::ViewRole;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut client = Client::connect(ClientConfig::default())?;
//! let rgb = vec![0u8; 128 * 128 * 3];
//! let views = [View { role: ViewRole::External, width: 128, height: 128, rgb: &rgb, segmentation: None }];
//! let served = client.step(&Observation { views: &views, proprio: &[0.0; 9], task: Default::default(), want_tracks: false })?;
//! println!("{:?}", served.action);
//! # Ok(()) }
//! ```
//!
//! Zero-copy: write the frame straight into the loaned request.
//!
//! ```no_run
//! # use samtm_client::{Client, ClientConfig, StepResult, StepShape, TaskSpec, ViewSpec, ViewRole};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut client = Client::connect(ClientConfig::default())?;
//! let views = [ViewSpec { role: ViewRole::External, width: 128, height: 128, has_segmentation: false }];
//! let shape = StepShape { views: &views, proprio_len: 9, task: TaskSpec::None, want_tracks: false };
//! let mut served = StepResult::default();
//! let mut loan = client.loan_step(&shape)?;
//! loan.rgb_mut(0)?.fill(128); // a renderer or camera driver writes here
//! loan.set_proprio(&[0.0; 9])?;
//! loan.send(&mut served)?;
//! # Ok(()) }
//! ```
//!
//! `step` copies the images once, from the caller's buffers straight into the loaned
//! shared-memory request; the service reads them there. `loan_step` removes that copy too: the
//! caller (a renderer, a camera driver) writes its frame into the loan itself. Depends on
//! neither candle nor tokio (checked by a test).

mod anticipate;
mod client;
mod error;
mod in_place;
mod observation;
mod result;

pub use client::{Client, ClientConfig, ClientWait};
pub use error::{ConnectError, StepError};
pub use in_place::{StepLoan, StepShape};
pub use observation::{EpisodeOptions, ModelName, Observation, Task, View};
pub use result::{Health, StepResult, Tracks};
pub use samtm_shm_schemas::payload::{TaskSpec, ViewSpec};
pub use samtm_shm_schemas::{Metric, Stage, ViewRole};

//! samtm-dataset

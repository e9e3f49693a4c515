//! samtm-models

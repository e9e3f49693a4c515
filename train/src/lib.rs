//! samtm-train

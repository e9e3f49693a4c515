//! samtm-benches

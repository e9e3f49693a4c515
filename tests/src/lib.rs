//! samtm-tests

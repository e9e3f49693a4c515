//! samtm-client

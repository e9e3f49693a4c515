//! samtm-service

//! samtm-shm-schemas

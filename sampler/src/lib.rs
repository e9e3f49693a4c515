//! samtm-sampler

//! libFuzzer target: arbitrary bytes become a request header (the first 192 bytes, field by
//! field) and its slice (the rest), then go through the service's decoding path: version and
//! kind, slice validation, the model-fit checks and query-point sampling on the client's label
//! maps. The harness panics only when an invariant breaks (a view outside the slice, a point
//! outside the image or on a pixel of another class); any panic inside the code is a finding.
#![no_main]

use libfuzzer_sys::fuzz_target;
use samtm_fuzz::{header_from_bytes, Decoder};

fuzz_target!(|data: &[u8]| {
    thread_local! {
        static DECODER: std::cell::RefCell<Decoder> = std::cell::RefCell::new(Decoder::pull_cube_tool());
    }
    let (header, slice) = header_from_bytes(data);
    DECODER.with(|d| {
        let _ = d.borrow_mut().decode(&header, slice);
    });
});

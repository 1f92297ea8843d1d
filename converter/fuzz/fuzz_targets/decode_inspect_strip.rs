//! Untrusted bytes through decode -> validate -> inspect -> strip (each output, then all)
//! -> encode. Any panic, overflow or abort is a bug; errors are the expected outcome.
#![no_main]

use libfuzzer_sys::fuzz_target;
use monolift_converter::{inspect, passes, proto, validate};
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(m) = proto::decode(data, Path::new("fuzz")) else {
        return;
    };
    // No model directory: external data is rejected, never read.
    if validate::validate(&m, None).is_err() {
        return;
    }
    let _ = inspect::inspect(&m).map(|r| inspect::render_text(&r));
    let outputs: Vec<String> = m
        .graph
        .as_ref()
        .map(|g| g.output.iter().map(|o| o.name.clone()).collect())
        .unwrap_or_default();
    for o in &outputs {
        let mut c = m.clone();
        if passes::strip::strip(&mut c, std::slice::from_ref(o)).is_ok() {
            let _ = proto::encode(&c);
        }
    }
    let mut c = m.clone();
    let _ = passes::strip::strip(&mut c, &outputs);
});

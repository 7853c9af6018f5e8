//! `protocol::decode` on any bytes: an error or a message whose fields are in range,
//! never a panic. The wire code is compiled from its own source files (it needs only
//! `quant`), so the fuzz build does not instrument OpenCV, ONNX Runtime and Zenoh.
#![no_main]

#[allow(dead_code)]
#[path = "../../crates/nqr-core/src/quant.rs"]
mod quant;

#[allow(dead_code)]
#[path = "../../crates/nqr-core/src/protocol.rs"]
mod protocol;

use libfuzzer_sys::fuzz_target;
use protocol::{Message, decode, is_robot_name};

fuzz_target!(|data: &[u8]| {
    // The model version the samples in the corpus carry, and one they do not.
    for model in ["nqr-0.2", "m"] {
        if let Ok(m) = decode(data, model) {
            let name = match &m {
                Message::Announce(a) => &a.grower,
                Message::Codes(c) => &c.grower,
                Message::Request(r) => &r.seeder,
                Message::Growth(g) => &g.grower,
                Message::Decision(d) => &d.seeder,
            };
            assert!(is_robot_name(name), "{name:?} decoded");
            // What decodes encodes back to a message that decodes.
            assert!(decode(&m.encode(model), model).is_ok());
        }
    }
});

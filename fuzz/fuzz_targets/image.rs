//! The image loader on any bytes: `camera::read_image` checks the header's size, then
//! OpenCV decodes; the result is an image or an error naming the file, never a panic or
//! a decode of a picture larger than `MAX_IMAGE_PIXELS`.
#![no_main]

use libfuzzer_sys::fuzz_target;
use nqr_vision::camera::{MAX_IMAGE_PIXELS, read_image};
use opencv::prelude::*;
use std::io::Write;

fuzz_target!(|data: &[u8]| {
    let mut f = tempfile::NamedTempFile::new_in("/dev/shm").unwrap();
    f.write_all(data).unwrap();
    match read_image(f.path()) {
        Ok(img) => {
            let pixels = img.rows() as usize * img.cols() as usize;
            assert!(pixels > 0 && pixels <= MAX_IMAGE_PIXELS, "{pixels} pixels");
        }
        Err(e) => assert!(e.to_string().contains(&*f.path().to_string_lossy()), "{e}"),
    }
});

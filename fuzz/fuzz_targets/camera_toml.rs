//! `camera.toml`: any bytes give a validated camera or an error.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap::core::io::camera_file::CameraFile;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(file) = CameraFile::parse(text, Path::new("camera.toml")) {
        let camera = file.camera().expect("a parsed camera file is valid");
        let _ = camera.scaled_to(camera.width / 2 + 1, camera.height / 2 + 1);
    }
});

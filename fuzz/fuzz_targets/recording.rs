//! Robot recordings (ROS 1 bags, MCAP): any bytes, as a file, open as a sequence or give an
//! error, and every frame of an opened one (the first four) loads or gives an error; never a
//! panic, an abort on a claimed size, or a hang.
//!
//! Input: byte 0 picks the colour topic (even: found by type; odd: the MCAP seeds' compressed
//! one); the rest is the file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pvmap::core::{Sequence, SequenceOptions};

fuzz_target!(|data: &[u8]| {
    let Some((&pick, file)) = data.split_first() else {
        return;
    };
    let path = std::env::temp_dir().join(format!("pvmap-fuzz-recording-{}", std::process::id()));
    std::fs::write(&path, file).expect("a temporary file");
    let options = SequenceOptions {
        rgb_topic: (pick % 2 == 1).then(|| "/camera/color/image_raw/compressed".to_string()),
        ..SequenceOptions::default()
    };
    if let Ok(sequence) = Sequence::open(&path, &options) {
        for i in 0..sequence.len().min(4) {
            let _ = sequence.load_frame(i);
        }
    }
});

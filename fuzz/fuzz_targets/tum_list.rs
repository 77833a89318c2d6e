//! TUM image lists (`rgb.txt`, `depth.txt`) and `associations.txt`: any bytes give entries or
//! an error, never a panic; kept entries have increasing finite timestamps.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap::core::io::tum::{parse_associations, parse_image_list};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(entries) = parse_image_list(text, Path::new("rgb.txt")) {
        assert!(entries.iter().all(|e| e.timestamp_s.is_finite()));
        assert!(entries
            .windows(2)
            .all(|w| w[0].timestamp_s < w[1].timestamp_s));
    }
    if let Ok(pairs) = parse_associations(text, Path::new("associations.txt")) {
        assert!(pairs
            .windows(2)
            .all(|w| w[0].rgb.timestamp_s < w[1].rgb.timestamp_s));
    }
});

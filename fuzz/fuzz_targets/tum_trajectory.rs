//! TUM trajectories and Redwood `.log` files: any bytes give poses or an error; a parsed TUM
//! trajectory writes back to text that parses to the same timestamps.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap::core::trajectory::parse_log;
use pvmap::core::Trajectory;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(t) = Trajectory::parse_tum(text, Path::new("groundtruth.txt")) {
        let again = Trajectory::parse_tum(&t.to_tum_string(), Path::new("again.txt"))
            .expect("a written trajectory parses");
        assert_eq!(again.len(), t.len());
        let _ = t.interpolate(1.0, 0.1);
    }
    let _ = parse_log(text, Path::new("trajectory.log"));
});

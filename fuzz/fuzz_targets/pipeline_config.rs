//! Pipeline configs (`pvmap map --config`): any bytes give a validated config or an error; a
//! parsed one gives SLAM and map configs and an empty map without a panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap::map::SemanticVoxelMap;
use pvmap::pipeline::PipelineConfig;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(config) = PipelineConfig::from_toml(text, Path::new("config.toml")) {
        let _ = config.slam_config();
        let _ = SemanticVoxelMap::new(config.map_config(), 37);
    }
});

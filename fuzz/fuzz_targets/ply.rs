//! PLY point clouds (ascii, binary little and big endian): any bytes give a cloud or an
//! error; a parsed cloud encodes and decodes back to the same number of points.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pvmap::core::ply::{encode_ply, parse_ply};
use pvmap::core::PlyEncoding;

fuzz_target!(|data: &[u8]| {
    if let Ok(cloud) = parse_ply(data, Path::new("cloud.ply")) {
        if let Ok(bytes) = encode_ply(&cloud, PlyEncoding::BinaryLittleEndian) {
            let again = parse_ply(&bytes, Path::new("again.ply")).expect("a written cloud parses");
            assert_eq!(again.len(), cloud.len());
        }
    }
});

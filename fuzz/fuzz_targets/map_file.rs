//! The native map file (`map.pvmap`): any bytes give a map or an error; a decoded map encodes
//! to bytes that decode to the same map.
//!
//! Input: byte 0 even: the rest are 5-byte edits `[offset u32 le][xor]` applied to a real map
//! file (a small map built here), then a truncation by the last 2 bytes; odd: the rest as the
//! file itself. With bit 1 of byte 0 clear the edited file's CRC-32 is fixed up, so the decoder
//! behind the checksum is reached (a crafted file passes the checksum).
#![no_main]

use std::path::Path;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pvmap::core::{Image, PinholeCamera, RgbdFrame, Se3};
use pvmap::map::{MapConfig, SemanticVoxelMap};
use pvmap::semantics::ProbabilityImage;

fn reference() -> &'static [u8] {
    static R: OnceLock<Vec<u8>> = OnceLock::new();
    R.get_or_init(|| {
        let (w, h) = (24, 16);
        let camera = PinholeCamera::new(20.0, 20.0, 11.5, 7.5, w, h).expect("camera");
        let rgb = Image::from_fn(w, h, |x, y| [x as u8 * 10, y as u8 * 15, 99]);
        let depth = Image::from_fn(w, h, |x, _| 1.0 + 0.02 * x as f32);
        let frame = RgbdFrame::new(0.0, rgb, depth).expect("frame");
        let probabilities = ProbabilityImage::uniform(w, h, 5).expect("probabilities");
        let mut map = SemanticVoxelMap::new(MapConfig::default(), 5).expect("map");
        map.integrate(0, &Se3::identity(), &frame, &camera, &probabilities)
            .expect("integrate");
        map.to_bytes()
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let bytes = if mode % 2 == 1 {
        rest.to_vec()
    } else {
        let mut bytes = reference().to_vec();
        let (edits, cut) = rest.split_at(rest.len() - rest.len() % 5);
        for e in edits.chunks_exact(5) {
            let offset = u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as usize % bytes.len();
            bytes[offset] ^= e[4];
        }
        if let [a, b] = cut.get(..2).unwrap_or_default() {
            let keep = u16::from_le_bytes([*a, *b]) as usize;
            bytes.truncate(keep.min(bytes.len()));
        }
        if mode & 2 == 0 && bytes.len() >= 4 {
            let body = bytes.len() - 4;
            let crc = crc32fast::hash(&bytes[..body]);
            bytes[body..].copy_from_slice(&crc.to_le_bytes());
        }
        bytes
    };
    if let Ok(map) = SemanticVoxelMap::from_bytes(&bytes, Path::new("map.pvmap")) {
        let again = SemanticVoxelMap::from_bytes(&map.to_bytes(), Path::new("again.pvmap"))
            .expect("round trip");
        assert_eq!(again.voxel_count(), map.voxel_count());
    }
});

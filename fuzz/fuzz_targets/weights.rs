//! Weight files (burnpack record + TOML model card): a real record of a small network,
//! corrupted by the fuzzer's input (byte edits and a truncation), and fuzzed card text; either
//! loads or gives an error naming the file, never a panic.
//!
//! Input: byte 0 selects what is fuzzed (even: the record, odd: the card); for the record the
//! rest is 5-byte edits `[offset u32 le][xor]`, the last 2 bytes a truncation length.
#![no_main]

use std::path::Path;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pvmap::pvnet::weights::{load_from_bytes, ModelCard};
use pvmap::pvnet::PvNetConfig;

struct Reference {
    card: String,
    record: Vec<u8>,
}

fn reference() -> &'static Reference {
    static R: OnceLock<Reference> = OnceLock::new();
    R.get_or_init(|| {
        let device = pvmap::pvnet::burn::tensor::Device::flex();
        let mut config = PvNetConfig::small(4);
        config.input_size = [32, 32];
        let net = config.init(&device).expect("a small network");
        let card = ModelCard::describe(&config, "small", "fuzzing");
        let dir = std::env::temp_dir().join(format!("pvmap-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("model.bpk");
        pvmap::pvnet::weights::save(&net, &card, &path).expect("save");
        let record = std::fs::read(&path).expect("read back");
        let card = std::fs::read_to_string(pvmap::pvnet::weights::card_path(&path)).expect("card");
        let _ = std::fs::remove_dir_all(&dir);
        Reference { card, record }
    })
}

fuzz_target!(|data: &[u8]| {
    let r = reference();
    let device = pvmap::pvnet::burn::tensor::Device::flex();
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let origin = Path::new("model.bpk");
    if mode % 2 == 1 {
        if let Ok(text) = std::str::from_utf8(rest) {
            let _ = load_from_bytes(text, &r.record, origin, &device);
        }
        return;
    }
    let mut record = r.record.clone();
    let (edits, cut) = rest.split_at(rest.len() - rest.len() % 5);
    for e in edits.chunks_exact(5) {
        let offset = u32::from_le_bytes([e[0], e[1], e[2], e[3]]) as usize % record.len();
        record[offset] ^= e[4];
    }
    if let [a, b] = cut.get(..2).unwrap_or_default() {
        let keep = u16::from_le_bytes([*a, *b]) as usize;
        if keep < record.len() {
            record.truncate(keep);
        }
    }
    let _ = load_from_bytes(&r.card, &record, origin, &device);
});

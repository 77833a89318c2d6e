//! Model cards: arbitrary text gives a resolved card or an error naming the card; a resolved
//! card is joined with a small real model (which refuses a card that disagrees with it) and,
//! where they agree, segments a small image, under a memory budget, never panicking.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pvmap_core::RgbImage;
use pvmap_onnx::{ModelCard, OnnxModel, OnnxSegmenter};

const MODELS: [(&str, &[u8]); 2] = [
    (
        "m.onnx",
        include_bytes!("../../../../tests/data/onnx/tiny_seg.onnx"),
    ),
    (
        "nhwc.onnx",
        include_bytes!("../../../../tests/data/onnx/tiny_seg_nhwc.onnx"),
    ),
];
const MEMORY_LIMIT_BYTES: u64 = 64 << 20;

/// A folder holding a 7-class palette (`seven.tsv`, the test models' classes), so that a card
/// can name it as well as a built-in set.
fn folder() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("pvmap-onnx-fuzz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let palette: String = (0..7)
            .map(|i| format!("{i}\tclass{i}\t{}\t{}\t{}\n", 30 * i, 255 - 30 * i, 7 * i))
            .collect();
        std::fs::write(dir.join("seven.tsv"), palette).expect("palette");
        dir
    })
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(card) = ModelCard::parse(text, &folder().join("card.toml")) else {
        return;
    };
    let file = card.card.model.file.clone();
    let Some((name, bytes)) = MODELS.iter().find(|(name, _)| file.as_os_str() == *name) else {
        return;
    };
    let Ok(model) = OnnxModel::from_bytes(bytes, &folder().join(name)) else {
        return;
    };
    model.set_memory_limit(Some(MEMORY_LIMIT_BYTES));
    let Ok(segmenter) = OnnxSegmenter::new(card, model) else {
        return;
    };
    let rgb = RgbImage::from_fn(13, 9, |x, y| {
        [(x * 19) as u8, (y * 27) as u8, ((x + y) * 5) as u8]
    });
    if let Ok(p) = segmenter.probabilities(&rgb) {
        assert_eq!(p.classes(), segmenter.card().labels.len());
        assert_eq!((p.width(), p.height()), rgb.dimensions());
    }
    if let Ok(labels) = segmenter.labels(&rgb) {
        assert_eq!(labels.dimensions(), rgb.dimensions());
    }
});

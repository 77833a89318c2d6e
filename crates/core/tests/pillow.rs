//! pvmap's image arithmetic against Pillow's own on a real 7-Scenes kitchen frame
//! (`tests/data/pil/`, written by `bench/make_pil_fixture.py` with Pillow 13.0): the resize
//! filters to the bit, nearest-neighbour indices, and how far pvmap's JPEG decoder is from
//! Pillow's (libjpeg-turbo).

use std::path::PathBuf;

use pvmap_core::io::images::read_rgb;
use pvmap_core::resample::{resize, Filter};

fn pil(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/pil")
        .join(name)
}

/// Every filter, shrinking, growing, mixed and one-axis, on a real crop: every byte equals
/// Pillow's.
#[test]
fn every_filter_equals_pillow_to_the_bit_on_a_real_crop() {
    let crop = read_rgb(pil("crop.png")).unwrap();
    let blob = std::fs::read(pil("crop_resized.bin")).unwrap();
    let index = std::fs::read_to_string(pil("crop_resized.txt")).unwrap();
    let mut cases = 0;
    for line in index.lines().filter(|l| !l.starts_with('#')) {
        let f: Vec<&str> = line.split('\t').collect();
        let filter = match f[0] {
            "bilinear" => Filter::Bilinear,
            "bicubic" => Filter::Bicubic,
            "lanczos" => Filter::Lanczos,
            "box" => Filter::Box,
            other => panic!("unknown filter {other} in crop_resized.txt"),
        };
        let (w, h, at): (u32, u32, usize) = (
            f[1].parse().unwrap(),
            f[2].parse().unwrap(),
            f[3].parse().unwrap(),
        );
        let ours = resize(&crop, (w, h), filter).unwrap();
        let theirs = &blob[at..at + (w * h * 3) as usize];
        let differ = ours
            .as_slice()
            .iter()
            .flatten()
            .zip(theirs)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(
            differ, 0,
            "{} to {w}x{h}: {differ} bytes differ from Pillow",
            f[0]
        );
        cases += 1;
    }
    assert_eq!(cases, 24, "the fixture's index lists 4 filters x 6 sizes");
}

/// The ADE20K model's input: the whole 640 x 480 frame stretched to 513 x 513 (shrinking
/// across, growing down) equals Pillow's `resize((513, 513), BILINEAR)` byte for byte.
#[test]
fn the_model_input_stretch_equals_pillow_on_a_whole_frame() {
    let frame = read_rgb(pil("kitchen_100.png")).unwrap();
    let theirs = read_rgb(pil("kitchen_100_513.png")).unwrap();
    let ours = resize(&frame, (513, 513), Filter::Bilinear).unwrap();
    assert_eq!(ours.dimensions(), theirs.dimensions());
    let differ = ours
        .as_slice()
        .iter()
        .zip(theirs.as_slice())
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(differ, 0, "{differ} of 513 x 513 pixels differ from Pillow");
}

/// Pillow's nearest-neighbour indices (the labels' resize back to the frame) for the
/// segmenters' sizes and some awkward ones, including 128 → 480 where the textbook
/// `⌊(o + ½)·from/to⌋` differs from Pillow at 28 outputs.
#[test]
fn nearest_indices_equal_pillow() {
    let text = std::fs::read_to_string(pil("nearest.txt")).unwrap();
    let mut pairs = 0;
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let f: Vec<&str> = line.split('\t').collect();
        let (from, to): (u32, u32) = (f[0].parse().unwrap(), f[1].parse().unwrap());
        let theirs: Vec<u32> = f[2].split(' ').map(|v| v.parse().unwrap()).collect();
        assert_eq!(
            pvmap_core::resample::nearest_indices(from, to),
            theirs,
            "{from} -> {to}"
        );
        pairs += 1;
    }
    assert_eq!(pairs, 8);
}

/// pvmap's JPEG decoder (the `image` crate's, zune-jpeg) on the real kitchen frame against
/// Pillow's libjpeg-turbo: JPEG decoders may differ in the inverse DCT and the chroma
/// upsampling, so this bounds the difference (measured: 14 % of the values differ, by 0.19
/// levels on average and 4 at most; bound: a mean under half a level, none off by more than 8)
/// and prints it. Needs `../shared/data`; says so and returns without it.
#[test]
fn jpeg_decoding_is_within_half_a_level_of_pillow() {
    let jpeg = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/rgbd/7scenes_redkitchen_300/frame-000100.color.jpg");
    if !jpeg.exists() {
        eprintln!("skipped: {} is absent", jpeg.display());
        return;
    }
    let ours = read_rgb(&jpeg).unwrap();
    let theirs = read_rgb(pil("kitchen_100.png")).unwrap();
    assert_eq!(ours.dimensions(), theirs.dimensions());
    let (mut sum, mut worst, mut differ) = (0u64, 0u8, 0usize);
    for (a, b) in ours
        .as_slice()
        .iter()
        .flatten()
        .zip(theirs.as_slice().iter().flatten())
    {
        let d = a.abs_diff(*b);
        sum += u64::from(d);
        worst = worst.max(d);
        differ += usize::from(d != 0);
    }
    let n = ours.as_slice().len() * 3;
    let mean = sum as f64 / n as f64;
    eprintln!(
        "JPEG against Pillow: {:.2} % of channel values differ, mean {mean:.3} levels, largest {worst}",
        100.0 * differ as f64 / n as f64
    );
    assert!(mean < 0.5 && worst <= 8, "mean {mean:.3}, largest {worst}");
}

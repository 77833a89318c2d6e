//! pvmap's ONNX engine against onnxruntime on files PyTorch and the project's converter wrote
//! (fixtures by `bench/make_onnx_fixture.py`, see `tests/data/SOURCES.md`).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use pvmap_onnx::card::Arithmetic;
use pvmap_onnx::{ModelCard, OnnxError, OnnxModel, OnnxSegmenter};
use pvmap_semantics::Segmenter;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/onnx")
        .join(name)
}

fn shipped_model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/ade20k/deeplabv3_mnv2_ade20k.onnx")
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// The largest absolute difference between two equally long outputs.
fn largest_difference(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max)
}

/// NCHW → channel-last.
fn to_hwc(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for k in 0..c {
        for p in 0..h * w {
            out[p * c + k] = x[k * h * w + p];
        }
    }
    out
}

/// A PyTorch export using every image operator of mobile segmentation networks (strided and
/// dilated depthwise convolutions, batch norm, HardSwish, squeeze-excite, pools, resizes to a
/// value's size, concat) gives onnxruntime's output within 1e-4.
#[test]
fn a_pytorch_export_matches_onnxruntime() {
    let model = OnnxModel::read(data("tiny_seg.onnx")).unwrap();
    let (h, w) = (37, 45);
    let input = to_hwc(&read_f32(&data("tiny_seg_input.bin")), 3, h, w);
    let expected = to_hwc(&read_f32(&data("tiny_seg_output.bin")), 7, h, w);
    let got = model.run(&input, [h, w]).unwrap();
    assert_eq!((got.height, got.width, got.channels), (h, w, 7));
    let worst = largest_difference(&got.data, &expected);
    assert!(worst < 1e-4, "largest difference from onnxruntime {worst}");
}

/// The shipped ADE20K model at 129 × 129 on a real image: the same labels as onnxruntime on
/// all but a sliver of pixels (ties in rounding), and its logits within 1e-3.
#[test]
fn the_shipped_model_matches_onnxruntime() {
    let model = OnnxModel::read(shipped_model()).unwrap();
    let rgb = pvmap_core::io::images::read_rgb(data("ade20k_129_input.png")).unwrap();
    let input: Vec<f32> = rgb
        .as_slice()
        .iter()
        .flat_map(|p| p.iter().map(|&v| f32::from(v) / 127.5 - 1.0))
        .collect();
    let got = model.run(&input, [129, 129]).unwrap();
    assert_eq!(got.channels, 151);
    let worst = worst_sampled_logit(&got, &data("ade20k_129_logits.txt"));
    assert!(
        worst < 1e-3,
        "largest logit difference from onnxruntime {worst}"
    );
    let labels: Vec<u16> = std::fs::read(data("ade20k_129_labels.bin"))
        .unwrap()
        .into_iter()
        .map(u16::from)
        .collect();
    let same = agreeing_labels(&got, &labels);
    assert!(
        same as f64 >= 0.999 * labels.len() as f64,
        "{same} of {} labels agree",
        labels.len()
    );
}

/// A card that disagrees with its model is refused naming both sides.
#[test]
fn a_card_that_disagrees_with_its_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(data("tiny_seg.onnx"), dir.path().join("m.onnx")).unwrap();
    let card = dir.path().join("card.toml");
    std::fs::write(
        &card,
        "[model]\nfile = \"m.onnx\"\n[input]\nsize = [37, 45]\n[output]\nlabels = \"nyuv2_13\"\n",
    )
    .unwrap();
    let err = OnnxSegmenter::from_card(&card).unwrap_err().to_string();
    assert!(
        err.contains("7 channels") && err.contains("14 classes") && err.contains("card.toml"),
        "{err}"
    );
    std::fs::write(&card, "[model]\nfile = \"m.onnx\"\n[input]\nsize = [37, 45]\nsizes = 3\n[output]\nlabels = \"nyuv2_13\"\n").unwrap();
    let err = ModelCard::read(&card).unwrap_err().to_string();
    assert!(err.contains("sizes"), "{err}");
}

/// A card with a label set of the right size makes a segmenter: `segment` answers at the
/// model's resolution (37 × 45, read by nearest neighbour), `probabilities` and `labels` at the
/// frame's, and the two agree.
#[test]
fn a_card_makes_a_segmenter() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(data("tiny_seg.onnx"), dir.path().join("m.onnx")).unwrap();
    let tsv: String = (0..7)
        .map(|i| format!("{i}\tclass{i}\t{i}\t0\t0\n"))
        .collect();
    std::fs::write(dir.path().join("seven.tsv"), tsv).unwrap();
    let card = dir.path().join("card.toml");
    std::fs::write(&card, "[model]\nname = \"tiny\"\nfile = \"m.onnx\"\n[input]\nsize = [37, 45]\nmean = [0.5, 0.5, 0.5]\nstd = 0.25\n[output]\nlabels = \"seven.tsv\"\n").unwrap();
    let mut seg = OnnxSegmenter::from_card(&card).unwrap();
    assert_eq!(seg.name(), "tiny");
    let frame = pvmap_core::RgbdFrame::new(
        0.0,
        pvmap_core::RgbImage::from_fn(64, 48, |x, y| [(x * 4) as u8, (y * 5) as u8, 99]),
        pvmap_core::DepthImage::filled(64, 48, 1.0),
    )
    .unwrap();
    let camera = pvmap_core::CameraPreset::PrimeSense
        .camera()
        .scaled_to(64, 48)
        .unwrap();
    let p = seg.segment(&frame, &camera).unwrap();
    assert_eq!((p.width(), p.height(), p.classes()), (45, 37, 7));
    pvmap_semantics::check_output(&seg, &frame, &p).unwrap();
    let full = seg.probabilities(&frame.rgb).unwrap();
    assert_eq!((full.width(), full.height()), (64, 48));
    assert_eq!(full, p.resized_nearest(64, 48).unwrap());
    let labels = seg.labels(&frame.rgb).unwrap();
    assert_eq!(labels.dimensions(), (64, 48));
    assert_eq!(labels, p.argmax_at(64, 48));
    let seg = seg.with_input_size([21, 33]).unwrap();
    assert_eq!(seg.input_size(), [21, 33]);
    // With bilinear interpolation of the scores, `segment` answers at the frame's size and the
    // labels are the argmax of the interpolated probabilities (not the nearest model labels).
    let text = std::fs::read_to_string(&card).unwrap();
    std::fs::write(
        &card,
        text.replace("[output]\n", "[output]\nresize = \"bilinear\"\n"),
    )
    .unwrap();
    let mut seg = OnnxSegmenter::from_card(&card).unwrap();
    let p = seg.segment(&frame, &camera).unwrap();
    assert_eq!((p.width(), p.height()), (64, 48));
    assert_eq!(seg.labels(&frame.rgb).unwrap(), p.argmax());
    assert_ne!(p, full, "bilinear and nearest scores differ somewhere");
}

/// The largest difference between `scores` and the sampled logits of a fixture (lines of
/// index into the `h × w × c` values, tab, onnxruntime's value).
fn worst_sampled_logit(scores: &pvmap_onnx::Scores, fixture: &Path) -> f32 {
    let text = std::fs::read_to_string(fixture).unwrap();
    let mut worst = 0.0f32;
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let (i, v) = line.split_once('\t').unwrap();
        let (i, v): (usize, f32) = (i.parse().unwrap(), v.parse().unwrap());
        worst = worst.max((scores.data[i] - v).abs());
    }
    worst
}

/// How many pixels' argmax of `scores` equals `labels` (the lowest class on ties).
fn agreeing_labels(scores: &pvmap_onnx::Scores, labels: &[u16]) -> usize {
    scores
        .data
        .chunks_exact(scores.channels)
        .zip(labels)
        .filter(|(px, &l)| {
            let best = px
                .iter()
                .enumerate()
                .fold(0, |b, (i, &v)| if v > px[b] { i } else { b });
            best == usize::from(l)
        })
        .count()
}

fn pil(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data/pil")
        .join(name)
}

/// The shipped ADE20K model at its released 513 × 513 on a real 7-Scenes kitchen frame (as
/// Pillow decoded it), preprocessed by pvmap (Pillow's bilinear stretch, to the bit): its
/// logits within 1e-3 of onnxruntime's on the input Pillow stretched, and the same labels on
/// ≥ 99.5 % of the pixels (`tests/data/pil`, by `bench/make_pil_fixture.py`).
#[test]
fn the_shipped_model_at_513_on_a_real_frame_gives_onnxruntimes_labels() {
    // The float arithmetic, which gives onnxruntime's results (the shipped card asks for int8:
    // `integer_arithmetic_stays_near_onnxruntime_on_a_real_frame`).
    let mut card = ModelCard::read(shipped_model().with_file_name("card.toml")).unwrap();
    assert_eq!(card.card.model.arithmetic, Arithmetic::Int8);
    card.card.model.arithmetic = Arithmetic::Float;
    let seg = OnnxSegmenter::new(card, OnnxModel::read(shipped_model()).unwrap()).unwrap();
    assert_eq!(seg.input_size(), [513, 513]);
    let rgb = pvmap_core::io::images::read_rgb(pil("kitchen_100.png")).unwrap();
    let stretched = pvmap_core::io::images::read_rgb(pil("kitchen_100_513.png")).unwrap();
    let expected_input: Vec<f32> = stretched
        .as_slice()
        .iter()
        .flat_map(|p| p.iter().map(|&v| f32::from(v) / 127.5 - 1.0))
        .collect();
    let input = seg.input_for(&rgb).unwrap();
    let worst_input = largest_difference(&input, &expected_input);
    assert!(
        worst_input <= 1e-6,
        "the input differs from Pillow's by {worst_input}"
    );
    let got = seg.scores(&rgb).unwrap();
    assert_eq!((got.height, got.width, got.channels), (513, 513, 151));
    let worst = worst_sampled_logit(&got, &pil("kitchen_100_513_logits.txt"));
    assert!(
        worst < 1e-3,
        "largest logit difference from onnxruntime {worst}"
    );
    let labels = pvmap_core::io::images::read_labels(pil("kitchen_100_513_labels.png")).unwrap();
    let same = agreeing_labels(&got, labels.as_slice());
    eprintln!(
        "ADE20K at 513 on kitchen frame 100: {same} of {} labels as onnxruntime's, logits within {worst:.2e}",
        labels.as_slice().len()
    );
    assert!(
        same as f64 >= 0.995 * labels.as_slice().len() as f64,
        "{same} of {} labels agree with onnxruntime",
        labels.as_slice().len()
    );
}

/// With integer arithmetic (the shipped card's `arithmetic = "int8"`: the published int8
/// weights times activations quantised per pixel) the shipped model at 513 × 513 on the real
/// kitchen frame stays close to the float path: onnxruntime's labels on ≥ 99.5 % of the pixels
/// (measured 99.985 %), closer than the TFLite runtime's int8 kernels come (98.99 % on this
/// frame, `bench/compare_segment.py`).
#[test]
fn integer_arithmetic_stays_near_onnxruntime_on_a_real_frame() {
    let model = OnnxModel::read(shipped_model()).unwrap();
    assert!(!model.int8_arithmetic());
    let model = model.with_int8_arithmetic(true);
    let rgb = pvmap_core::io::images::read_rgb(pil("kitchen_100_513.png")).unwrap();
    let input: Vec<f32> = rgb
        .as_slice()
        .iter()
        .flat_map(|p| p.iter().map(|&v| f32::from(v) / 127.5 - 1.0))
        .collect();
    let got = model.run(&input, [513, 513]).unwrap();
    let labels = pvmap_core::io::images::read_labels(pil("kitchen_100_513_labels.png")).unwrap();
    let same = agreeing_labels(&got, labels.as_slice());
    let n = labels.as_slice().len();
    eprintln!("int8 arithmetic: {same} of {n} labels as onnxruntime's");
    assert!(same as f64 >= 0.995 * n as f64, "{same} of {n}");
}

/// A forward's memory is known from its plan: the shipped model's peak grows with the input's
/// pixels (about 16× from 513 to 2049), and a size over the limit is refused in well under a
/// second, naming the model, the node, its shape and the bytes, before anything is allocated
/// (`pvmap segment --input-size 8001` used to take the machine's 24 GB and be killed).
#[test]
fn a_forward_over_the_memory_limit_is_refused_before_it_allocates() {
    let model = OnnxModel::read(shipped_model()).unwrap();
    let small = model.peak_memory([513, 513]).unwrap();
    let large = model.peak_memory([2049, 2049]).unwrap();
    eprintln!(
        "peak memory: 513: {:.3} GB, 2049: {:.3} GB",
        small as f64 / 1e9,
        large as f64 / 1e9
    );
    assert!(
        small > 100_000_000 && small < 2_000_000_000,
        "{small} bytes at 513"
    );
    let ratio = large as f64 / small as f64;
    assert!((12.0..17.0).contains(&ratio), "2049 over 513: {ratio}");
    model.set_memory_limit(Some(4_000_000_000));
    let started = std::time::Instant::now();
    let err = model.peak_memory([8001, 8001]).unwrap_err();
    assert!(
        started.elapsed().as_secs_f64() < 1.0,
        "{:?}",
        started.elapsed()
    );
    let text = err.to_string();
    assert!(matches!(err, OnnxError::Memory { .. }), "{text}");
    assert!(
        text.contains("deeplabv3_mnv2_ade20k.onnx")
            && text.contains("8001x8001")
            && text.contains("node")
            && text.contains("memory limit of 4.00 GB")
            && text.contains("--memory-limit"),
        "{text}"
    );
    // Within the limit it still plans; with no limit anything plans.
    assert_eq!(model.output_shape([513, 513]).unwrap(), [513, 513, 151]);
    model.set_memory_limit(None);
    assert_eq!(model.memory_limit(), None);
}

/// A tiny model whose `Resize` asks for 3 × 100000 × 100000 values (120 GB) is refused when
/// it is planned, naming the node and the bytes, instead of aborting on the allocation.
/// A model of the default operator set, version 13, around `graph`.
fn opset_13(graph: pvmap_onnx::proto::GraphProto) -> pvmap_onnx::proto::ModelProto {
    use pvmap_onnx::proto::*;
    ModelProto {
        ir_version: 8,
        opset_import: vec![OperatorSetIdProto {
            domain: String::new(),
            version: 13,
        }],
        graph: Some(graph),
        ..Default::default()
    }
}

/// A graph input or output of `f32` values and dimensions `dims` (0: left free).
fn float_value(name: &str, dims: &[i64]) -> pvmap_onnx::proto::ValueInfoProto {
    use pvmap_onnx::proto::*;
    ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto {
                elem_type: 1,
                shape: Some(TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&v| DimensionProto {
                            dim_value: v,
                            ..Default::default()
                        })
                        .collect(),
                }),
            }),
        }),
    }
}

#[test]
fn a_resize_to_an_enormous_size_is_refused_when_planned() {
    use prost::Message;
    use pvmap_onnx::proto::*;
    let value = float_value;
    let model = opset_13(GraphProto {
        node: vec![NodeProto {
            input: vec!["image".into(), String::new(), "scales".into()],
            output: vec!["logits".into()],
            name: "huge_resize".into(),
            op_type: "Resize".into(),
            ..Default::default()
        }],
        initializer: vec![TensorProto {
            dims: vec![4],
            data_type: 1,
            float_data: vec![1.0, 1.0, 12_500.0, 12_500.0],
            name: "scales".into(),
            ..Default::default()
        }],
        input: vec![value("image", &[1, 3, 8, 8])],
        output: vec![value("logits", &[1, 3, 100_000, 100_000])],
        ..Default::default()
    });
    let bytes = model.encode_to_vec();
    assert!(bytes.len() < 2048, "{} bytes", bytes.len());
    let model = OnnxModel::from_bytes(&bytes, Path::new("huge_resize.onnx")).unwrap();
    let started = std::time::Instant::now();
    let err = model.output_shape([8, 8]).unwrap_err();
    assert!(
        started.elapsed().as_secs_f64() < 1.0,
        "{:?}",
        started.elapsed()
    );
    let text = err.to_string();
    assert!(
        matches!(err, OnnxError::Memory { .. })
            && text.contains("huge_resize.onnx")
            && text.contains("huge_resize")
            && text.contains("[100000, 100000, 3]"),
        "{text}"
    );
}

/// Truncated files and unsupported operators are refused naming the file (and node).
#[test]
fn bad_files_are_refused_by_name() {
    let bytes = std::fs::read(data("tiny_seg.onnx")).unwrap();
    let err = OnnxModel::from_bytes(&bytes[..bytes.len() / 2], Path::new("cut.onnx")).unwrap_err();
    assert!(
        matches!(err, OnnxError::Decode { .. }) && err.to_string().contains("cut.onnx"),
        "{err}"
    );
    let err = OnnxModel::from_bytes(b"not a model at all", Path::new("junk.onnx")).unwrap_err();
    assert!(err.to_string().contains("junk.onnx"), "{err}");
    // The shipped model renamed to an operator the engine lacks.
    let mut model =
        <pvmap_onnx::proto::ModelProto as prost::Message>::decode(bytes.as_slice()).unwrap();
    let graph = model.graph.as_mut().unwrap();
    let conv = graph.node.iter_mut().find(|n| n.op_type == "Conv").unwrap();
    conv.op_type = "GridSample".into();
    let name = if conv.name.is_empty() {
        conv.output[0].clone()
    } else {
        conv.name.clone()
    };
    let edited = prost::Message::encode_to_vec(&model);
    let m = OnnxModel::from_bytes(&edited, Path::new("edited.onnx")).unwrap();
    let err = m
        .run(&vec![0.0; 37 * 45 * 3], [37, 45])
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("edited.onnx") && err.contains("GridSample") && err.contains(&name),
        "{err}"
    );
    // Input of the wrong size.
    let m = OnnxModel::from_bytes(&bytes, Path::new("ok.onnx")).unwrap();
    let err = m.run(&[0.0; 10], [37, 45]).unwrap_err().to_string();
    assert!(err.contains("needs"), "{err}");
}

/// The TensorFlow-style export (NHWC input opened by a Transpose, NHWC output) runs and gives
/// the NCHW model's scores; its card must say `layout = "nhwc"`, and one that says otherwise is
/// refused naming both.
#[test]
fn an_nhwc_export_runs_and_its_card_must_say_so() {
    let (h, w) = (37, 45);
    let input = to_hwc(&read_f32(&data("tiny_seg_input.bin")), 3, h, w);
    let expected = to_hwc(&read_f32(&data("tiny_seg_output.bin")), 7, h, w);
    let model = OnnxModel::read(data("tiny_seg_nhwc.onnx")).unwrap();
    assert!(model.input_is_nhwc());
    assert_eq!(model.input_channels(), Some(3));
    let got = model.run(&input, [h, w]).unwrap();
    let worst = largest_difference(&got.data, &expected);
    assert!(worst < 1e-4, "largest difference {worst}");

    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(data("tiny_seg_nhwc.onnx"), dir.path().join("m.onnx")).unwrap();
    let tsv: String = (0..7)
        .map(|i| format!("{i}\tclass{i}\t{i}\t0\t0\n"))
        .collect();
    std::fs::write(dir.path().join("seven.tsv"), tsv).unwrap();
    let card = dir.path().join("card.toml");
    let text = |layout: &str| {
        format!("[model]\nfile = \"m.onnx\"\n[input]\nlayout = \"{layout}\"\nsize = [37, 45]\n[output]\nlabels = \"seven.tsv\"\n")
    };
    std::fs::write(&card, text("nchw")).unwrap();
    let err = OnnxSegmenter::from_card(&card).unwrap_err().to_string();
    assert!(
        err.contains("nchw") && err.contains("NHWC") && err.contains("card.toml"),
        "{err}"
    );
    std::fs::write(&card, text("nhwc")).unwrap();
    let seg = OnnxSegmenter::from_card(&card).unwrap();
    assert_eq!(seg.label_set().len(), 7);
}

/// An FCN/U-Net-style decoder: transposed convolutions (with a batch norm folded into one, and
/// output padding) and a softmax over channels give onnxruntime's probabilities within 1e-5.
#[test]
fn transposed_convolutions_and_softmax_match_onnxruntime() {
    let model = OnnxModel::read(data("tiny_upsample.onnx")).unwrap();
    let input = to_hwc(&read_f32(&data("tiny_upsample_input.bin")), 4, 9, 11);
    let expected = to_hwc(&read_f32(&data("tiny_upsample_output.bin")), 5, 36, 44);
    assert_eq!(model.output_shape([9, 11]).unwrap(), [36, 44, 5]);
    let got = model.run(&input, [9, 11]).unwrap();
    let worst = largest_difference(&got.data, &expected);
    assert!(worst < 1e-5, "largest difference from onnxruntime {worst}");
}

/// A model's bytes and the weights it holds: the 3×3 weights and bias, the 5×5 weights, and
/// the batch norm's gamma, beta, mean and variance (one value for every channel).
struct SameConvolutions {
    bytes: Vec<u8>,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    bn: [f32; 4],
}

/// A hand-made ONNX graph of dense "same" convolutions: 3×3 (`c0 → c1` channels) + batch norm
/// + ReLU, then 5×5 (`c1 → c2`). Weights are deterministic noise.
fn same_convolutions_model_of([c0, c1, c2]: [usize; 3]) -> SameConvolutions {
    use prost::Message;
    use pvmap_onnx::proto::*;
    let noise = |n: usize, seed: u64| -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
            })
            .collect()
    };
    let (w1, w2) = (noise(c1 * c0 * 9, 1), noise(c2 * c1 * 25, 2));
    let b1 = noise(c1, 3);
    let (i0, i1, i2) = (c0 as i64, c1 as i64, c2 as i64);
    // gamma, beta, mean, variance of the batch norm (variance positive).
    let bn = [1.5f32, -0.25, 0.125, 0.5];
    let tensor = |name: &str, dims: &[i64], v: &[f32]| TensorProto {
        dims: dims.to_vec(),
        data_type: 1,
        float_data: v.to_vec(),
        name: name.into(),
        ..Default::default()
    };
    let ints = |name: &str, v: &[i64]| AttributeProto {
        name: name.into(),
        ints: v.to_vec(),
        r#type: 7,
        ..Default::default()
    };
    let node =
        |op: &str, inputs: &[&str], output: &str, attribute: Vec<AttributeProto>| NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            name: output.into(),
            op_type: op.into(),
            attribute,
            ..Default::default()
        };
    // [1, C, H, W] with H and W left free (0).
    let value = |name: &str, channels: i64| float_value(name, &[1, channels, 0, 0]);
    let model = opset_13(GraphProto {
        node: vec![
            node(
                "Conv",
                &["image", "w1", "b1"],
                "c1",
                vec![ints("pads", &[1, 1, 1, 1])],
            ),
            node(
                "BatchNormalization",
                &["c1", "gamma", "beta", "mean", "var"],
                "n1",
                vec![],
            ),
            node("Relu", &["n1"], "r1", vec![]),
            node(
                "Conv",
                &["r1", "w2"],
                "scores",
                vec![ints("pads", &[2, 2, 2, 2])],
            ),
        ],
        initializer: vec![
            tensor("w1", &[i1, i0, 3, 3], &w1),
            tensor("b1", &[i1], &b1),
            tensor("gamma", &[i1], &vec![bn[0]; c1]),
            tensor("beta", &[i1], &vec![bn[1]; c1]),
            tensor("mean", &[i1], &vec![bn[2]; c1]),
            tensor("var", &[i1], &vec![bn[3]; c1]),
            tensor("w2", &[i2, i1, 5, 5], &w2),
        ],
        input: vec![value("image", i0)],
        output: vec![value("scores", i2)],
        ..Default::default()
    });
    SameConvolutions {
        bytes: model.encode_to_vec(),
        w1,
        b1,
        w2,
        bn,
    }
}

/// The textbook "same" convolution of an `h × w × cin` channel-last image, in `f64`.
fn same_convolution(
    x: &[f64],
    [h, w, cin]: [usize; 3],
    wt: &[f32],
    cout: usize,
    k: usize,
) -> Vec<f64> {
    let half = (k / 2) as isize;
    let mut out = vec![0.0; h * w * cout];
    for y in 0..h as isize {
        for xx in 0..w as isize {
            for co in 0..cout {
                let mut acc = 0.0;
                for ci in 0..cin {
                    for dy in 0..k as isize {
                        for dx in 0..k as isize {
                            let (sy, sx) = (y + dy - half, xx + dx - half);
                            if sy < 0 || sx < 0 || sy >= h as isize || sx >= w as isize {
                                continue;
                            }
                            let v = x[((sy as usize) * w + sx as usize) * cin + ci];
                            acc += v * f64::from(
                                wt[((co * cin + ci) * k + dy as usize) * k + dx as usize],
                            );
                        }
                    }
                }
                out[((y as usize) * w + xx as usize) * cout + co] = acc;
            }
        }
    }
    out
}

#[test]
fn dense_same_convolutions_run_by_winograd_and_equal_the_definition() {
    // Expect: with 64 channels, at 20x24 both convolutions run on the engine's Winograd path
    // (F(4x4, 3x3) and F(2x2, 5x5), profiled as "conv winograd"), at 21x25 on the im2col path,
    // and with 32 channels on the im2col path at either size; all equal the textbook
    // convolutions (batch norm and ReLU between) to 1e-5 of the largest output.
    for (channels, sizes) in [
        (64, [([20, 24], 2), ([21, 25], 0)]),
        (32, [([20, 24], 0), ([21, 25], 0)]),
    ] {
        same_convolutions_match_the_definition(channels, sizes);
    }
}

fn same_convolutions_match_the_definition(c: usize, sizes: [([usize; 2], usize); 2]) {
    let SameConvolutions {
        bytes,
        w1,
        b1,
        w2,
        bn,
    } = same_convolutions_model_of([c, c, c]);
    let model = OnnxModel::from_bytes(&bytes, Path::new("same_convs.onnx")).unwrap();
    for (size, winograd) in sizes {
        let [h, w] = size;
        let image: Vec<f32> = (0..h * w * c)
            .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        let (scores, steps) = model.run_profiled(&image, size).unwrap();
        assert_eq!([scores.height, scores.width, scores.channels], [h, w, c]);
        let on_winograd = steps.iter().filter(|s| s.kind == "conv winograd").count();
        assert_eq!(on_winograd, winograd, "{h}x{w}: {steps:?}");
        let x: Vec<f64> = image.iter().map(|&v| f64::from(v)).collect();
        let mut y = same_convolution(&x, [h, w, c], &w1, c, 3);
        let scale = f64::from(bn[0]) / (f64::from(bn[3]) + 1e-5).sqrt();
        for (i, v) in y.iter_mut().enumerate() {
            let z = (*v + f64::from(b1[i % c]) - f64::from(bn[2])) * scale + f64::from(bn[1]);
            *v = z.max(0.0);
        }
        let expected = same_convolution(&y, [h, w, c], &w2, c, 5);
        let worst = scores
            .data
            .iter()
            .zip(&expected)
            .map(|(&a, &b)| (f64::from(a) - b).abs())
            .fold(0.0, f64::max);
        let largest = expected.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(largest > 1.0, "a test of something: largest {largest}");
        assert!(
            worst < 1e-5 * largest,
            "{c} channels, {h}x{w}: worst difference {worst} (largest {largest})"
        );
    }
}

#[test]
fn values_asked_for_are_the_nodes_own_outputs() {
    // Expect: asking for `c1` (a convolution whose batch norm and ReLU are otherwise folded
    // into it) gives the textbook convolution plus its bias, `r1` the batch norm and ReLU of
    // that, and the output is unchanged (1e-5 of the largest value); a name no node writes and
    // a weight are errors naming them.
    let c = 8;
    let SameConvolutions {
        bytes, w1, b1, bn, ..
    } = same_convolutions_model_of([c, c, c]);
    let model = OnnxModel::from_bytes(&bytes, Path::new("same_convs.onnx")).unwrap();
    let [h, w] = [9, 11];
    let image: Vec<f32> = (0..h * w * c)
        .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let plain = model.run(&image, [h, w]).unwrap();
    let (scores, values) = model
        .run_with_values(&image, [h, w], &["c1", "r1"])
        .unwrap();
    let x: Vec<f64> = image.iter().map(|&v| f64::from(v)).collect();
    let conv: Vec<f64> = same_convolution(&x, [h, w, c], &w1, c, 3)
        .iter()
        .enumerate()
        .map(|(i, v)| v + f64::from(b1[i % c]))
        .collect();
    let scale = f64::from(bn[0]) / (f64::from(bn[3]) + 1e-5).sqrt();
    let relu: Vec<f64> = conv
        .iter()
        .map(|v| ((v - f64::from(bn[2])) * scale + f64::from(bn[1])).max(0.0))
        .collect();
    let close = |got: &[f32], want: &[f64], what: &str| {
        let largest = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let worst = got
            .iter()
            .zip(want)
            .map(|(&a, &b)| (f64::from(a) - b).abs())
            .fold(0.0, f64::max);
        assert!(
            largest > 0.5 && worst < 1e-5 * largest,
            "{what}: {worst} of {largest}"
        );
    };
    assert_eq!(values.len(), 2);
    assert_eq!(
        [values[0].height, values[0].width, values[0].channels],
        [h, w, c]
    );
    close(&values[0].data, &conv, "c1");
    close(&values[1].data, &relu, "r1");
    let plain64: Vec<f64> = plain.data.iter().map(|&v| f64::from(v)).collect();
    close(&scores.data, &plain64, "scores");
    for (name, says) in [("nope", "no value"), ("w1", "a constant")] {
        let err = model
            .run_with_values(&image, [h, w], &[name])
            .unwrap_err()
            .to_string();
        assert!(err.contains(name) && err.contains(says), "{err}");
        let err = model
            .run_values(&image, [h, w], &[name])
            .unwrap_err()
            .to_string();
        assert!(err.contains(name) && err.contains(says), "{err}");
    }
    // The values alone: the same numbers, bit for bit, from a plan without the later steps.
    let only = model.run_values(&image, [h, w], &["c1", "r1"]).unwrap();
    assert_eq!(only.len(), 2);
    assert_eq!(only[0].data, values[0].data);
    assert_eq!(only[1].data, values[1].data);
}

//! Weights made in PyTorch load into pvmap's modules through a name map (fixtures:
//! `tests/data/torch/`, written by `bench/make_torch_fixture.py` with PyTorch 2.15).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use burn::store::{bridge, ModuleStore, PytorchStore};
use burn::tensor::{Device, Tensor, TensorData};
use pvmap::pvnet::net::{VoxelNet, VoxelNetConfig};
use pvmap::pvnet::weights::{export_safetensors, import_into, NameMap};
use pvmap::pvnet::PvNetError;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/torch")
        .join(name)
}

fn tiny(classes: usize) -> VoxelNetConfig {
    VoxelNetConfig {
        classes,
        local: vec![8],
        global: vec![8, 16],
        head: vec![16, 8],
    }
}

/// The fixture's input tensors and PyTorch's output, read with the same PyTorch reader.
fn io() -> (TensorData, TensorData, Vec<f32>) {
    let mut store = PytorchStore::from_file(data("voxelnet_tiny_io.pt"));
    let mut get = |name: &str| {
        let t = store.get_tensor(name).unwrap().unwrap();
        bridge::to_data(t).unwrap()
    };
    let (points, valid, output) = (get("points"), get("valid"), get("output"));
    (points, valid, output.try_to_vec::<f32>().unwrap())
}

fn run(net: &VoxelNet, points: &TensorData, valid: &TensorData, device: &Device) -> Vec<f32> {
    let p = Tensor::<3>::from_data(points.clone(), device);
    let v = Tensor::<3>::from_data(valid.clone(), device);
    net.point_scores(p, v)
        .into_data()
        .try_to_vec::<f32>()
        .unwrap()
}

#[test]
fn pytorch_state_dict_loads_through_a_name_map_and_matches_pytorch() {
    // Expect: every parameter is taken, only BN step counters are left, outputs match to 1e-5.
    let device = Device::flex();
    let names = NameMap::read(&data("voxelnet_tiny_names.toml")).unwrap();
    let (net, report) =
        import_into(tiny(5).init(&device), &data("voxelnet_tiny.pt"), &names).unwrap();
    // 5 MLP layers × (conv weight, bias, gamma, beta, mean, var) + the score's weight and bias.
    assert_eq!(report.applied, 5 * 6 + 2);
    assert!(report
        .unused
        .iter()
        .all(|u| u.ends_with("num_batches_tracked")));
    assert_eq!(report.unused.len(), 5);
    let (points, valid, expected) = io();
    let ours = run(&net, &points, &valid, &device);
    assert_eq!(ours.len(), expected.len());
    let diff = ours
        .iter()
        .zip(&expected)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(diff < 1e-5, "max |pvmap − PyTorch| = {diff}");
    // Not vacuous: a freshly initialised network disagrees.
    let fresh = run(&tiny(5).init(&device), &points, &valid, &device);
    assert!(fresh
        .iter()
        .zip(&expected)
        .any(|(a, b)| (a - b).abs() > 1e-2));
}

#[test]
fn without_the_name_map_the_error_names_missing_and_unused_tensors() {
    // Expect: an error naming the file, a missing pvmap tensor and an unused PyTorch one.
    let device = Device::flex();
    let err = import_into(
        tiny(5).init(&device),
        &data("voxelnet_tiny.pt"),
        &NameMap::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("voxelnet_tiny.pt"), "{err}");
    assert!(err.contains("global.0.conv.weight"), "{err}");
    assert!(err.contains("classifier.bias"), "{err}");
}

#[test]
fn a_tensor_of_the_wrong_shape_is_named_with_both_shapes() {
    // Expect: 6 classes against the file's 5 names score.weight and both shapes.
    let device = Device::flex();
    let names = NameMap::read(&data("voxelnet_tiny_names.toml")).unwrap();
    let err = import_into(tiny(6).init(&device), &data("voxelnet_tiny.pt"), &names)
        .unwrap_err()
        .to_string();
    assert!(err.contains("score."), "{err}");
    assert!(
        err.contains("[5, 8, 1]") && err.contains("[6, 8, 1]"),
        "{err}"
    );
}

#[test]
fn missing_truncated_and_bad_map_files_are_errors() {
    // Expect: each bad input gives a Weights error naming its file, never a panic.
    let device = Device::flex();
    let dir = tempfile::tempdir().unwrap();
    let names = NameMap::read(&data("voxelnet_tiny_names.toml")).unwrap();
    let missing = dir.path().join("nothing.pt");
    let err = import_into(tiny(5).init(&device), &missing, &names).unwrap_err();
    assert!(matches!(err, PvNetError::Weights { ref path, .. } if path == &missing));

    let bytes = std::fs::read(data("voxelnet_tiny.pt")).unwrap();
    for cut in [0, 10, bytes.len() / 2, bytes.len() - 30] {
        let truncated = dir.path().join(format!("cut{cut}.pt"));
        std::fs::write(&truncated, &bytes[..cut]).unwrap();
        let err = import_into(tiny(5).init(&device), &truncated, &names).unwrap_err();
        assert!(
            matches!(err, PvNetError::Weights { ref path, .. } if path == &truncated),
            "{err}"
        );
    }

    let bad = dir.path().join("names.toml");
    std::fs::write(&bad, "rename = [['(unclosed', 'x']]").unwrap();
    let err = NameMap::read(&bad).unwrap_err().to_string();
    assert!(
        err.contains("names.toml") && err.contains("compile"),
        "{err}"
    );
}

#[test]
fn safetensors_export_imports_back_identically() {
    // Expect: export under pvmap's names → import with an empty map → identical outputs.
    let device = Device::flex();
    let names = NameMap::read(&data("voxelnet_tiny_names.toml")).unwrap();
    let (net, _) = import_into(tiny(5).init(&device), &data("voxelnet_tiny.pt"), &names).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("tiny.safetensors");
    export_safetensors(&net, &file).unwrap();
    let (back, report) = import_into(tiny(5).init(&device), &file, &NameMap::default()).unwrap();
    assert!(report.unused.is_empty(), "{:?}", report.unused);
    let (points, valid, _) = io();
    assert_eq!(
        run(&net, &points, &valid, &device),
        run(&back, &points, &valid, &device)
    );
}

//! Fuses a sequence's frames into one coloured point cloud in the world frame using its
//! ground-truth poses, and writes it as PLY: a quick check that a dataset's depth, intrinsics
//! and poses agree (misaligned copies of a wall mean one of them is wrong).
//!
//! ```sh
//! cargo run --release --example ground_truth_cloud -- tests/data/redwood_5 out.ply
//! ```

use anyhow::{bail, Context, Result};
use pvmap::core::{
    back_project, write_ply, BackProjectOptions, PlyEncoding, PointCloud, Sequence, SequenceOptions,
};

/// Keep every n-th point of each frame, so long sequences stay a manageable size.
const POINT_STRIDE: usize = 4;
/// Ignore depth beyond this range, where Kinect-class noise dominates.
const MAX_DEPTH_M: f32 = 4.0;
/// Largest gap in the ground truth to interpolate over, in seconds.
const MAX_GROUND_TRUTH_GAP_S: f64 = 0.1;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [sequence_path, output] = args.as_slice() else {
        bail!("usage: ground_truth_cloud SEQUENCE OUTPUT.ply");
    };
    let sequence = Sequence::open(sequence_path, &SequenceOptions::default())
        .with_context(|| format!("opening {sequence_path}"))?;
    if sequence.ground_truth().is_none() {
        bail!("{sequence_path} has no ground truth to place the frames with");
    }
    let options = BackProjectOptions {
        max_depth_m: MAX_DEPTH_M,
        ..Default::default()
    };
    let mut world = PointCloud {
        colors: Some(Vec::new()),
        ..Default::default()
    };
    let mut skipped = 0;
    for (i, frame) in sequence.frames().enumerate() {
        let Some(world_from_camera) = sequence.ground_truth_pose(i, MAX_GROUND_TRUTH_GAP_S) else {
            skipped += 1;
            continue;
        };
        let frame = frame?;
        let cloud = back_project(
            &frame.depth_m,
            Some(&frame.rgb),
            sequence.camera(),
            &options,
        )?
        .transformed(&world_from_camera);
        let colors = cloud.colors.unwrap_or_default();
        world
            .positions
            .extend(cloud.positions.iter().step_by(POINT_STRIDE));
        if let Some(out) = world.colors.as_mut() {
            out.extend(colors.iter().step_by(POINT_STRIDE));
        }
    }
    write_ply(output, &world, PlyEncoding::BinaryLittleEndian)?;
    println!(
        "{} points from {} frames ({skipped} without ground truth) written to {output}",
        world.len(),
        sequence.len() - skipped
    );
    Ok(())
}

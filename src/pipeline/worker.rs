//! The pipeline's worker thread: it owns the segmenter and the map, and takes keyframes,
//! re-anchor and save jobs in order from a bounded channel.

use std::collections::BTreeMap;
use std::sync::mpsc::{self, Receiver, Sender};
use std::thread::JoinHandle;

use pvmap_core::{Anchor, KeyframeId, LabelImage, PinholeCamera, RgbdFrame, Se3};
use pvmap_map::{ObservationId, SemanticVoxelMap};
use pvmap_semantics::{ConfusionMatrix, Segmenter};

use super::{FrameIndex, LabelTruth, PipelineError, Result};

/// A job for the worker.
pub(super) enum Job {
    Keyframe {
        /// Its id in the map.
        id: ObservationId,
        /// The frame's index in the input.
        frame_index: FrameIndex,
        /// Where it hangs in the SLAM graph, and that keyframe's pose when the job was made
        /// (or last corrected).
        anchor: Anchor,
        world_from_keyframe: Se3,
        frame: Box<RgbdFrame>,
        /// Send the keyframe's label image back with the result.
        labels: bool,
    },
    /// Move the map's observations to these keyframe poses.
    Reanchor(BTreeMap<KeyframeId, Se3>),
    /// Save the map to this path and report.
    Save(
        std::path::PathBuf,
        mpsc::Sender<std::result::Result<(), pvmap_map::MapError>>,
    ),
}

/// What the worker says about a keyframe.
pub(super) struct WorkerResult {
    pub(super) observation: ObservationId,
    /// The frame it was made from.
    pub(super) frame: FrameIndex,
    /// Its label image where the job asked for it, or what went wrong segmenting or fusing
    /// it.
    pub(super) result: Result<Option<LabelImage>>,
    /// Time in the segmenter and in fusion, microseconds.
    pub(super) segment_us: u64,
    pub(super) fuse_us: u64,
}

/// The worker's state returned when it finishes.
pub(super) struct WorkerOutput {
    pub(super) map: SemanticVoxelMap,
    pub(super) confusion: Option<ConfusionMatrix>,
}

/// Starts the worker on `map`; it runs until the job channel closes and returns the map.
pub(super) fn spawn(
    camera: PinholeCamera,
    mut segmenter: Box<dyn Segmenter>,
    mut truth: Option<LabelTruth>,
    mut map: SemanticVoxelMap,
    job_rx: Receiver<Job>,
    result_tx: Sender<WorkerResult>,
) -> Result<JoinHandle<WorkerOutput>> {
    let void = segmenter.label_set().void();
    let classes = segmenter.label_set().len();
    std::thread::Builder::new()
        .name("pvmap-segment".into())
        .spawn(move || -> WorkerOutput {
            let mut confusion: Option<ConfusionMatrix> = None;
            for job in job_rx {
                match job {
                    Job::Keyframe {
                        id,
                        frame_index,
                        anchor,
                        world_from_keyframe,
                        frame,
                        labels,
                    } => {
                        // A keyframe the segmenter or the map cannot take is reported and
                        // skipped; the run and the map built so far go on.
                        let (mut segment_us, mut fuse_us) = (0u64, 0u64);
                        let mut segment_and_fuse = || -> Result<Option<LabelImage>> {
                            let started = std::time::Instant::now();
                            let probabilities =
                                segmenter.segment(&frame, &camera).and_then(|p| {
                                    pvmap_semantics::check_output(segmenter.as_ref(), &frame, &p)?;
                                    Ok(p)
                                })?;
                            segment_us = started.elapsed().as_micros() as u64;
                            let gt = truth.as_mut().and_then(|t| t(&frame));
                            let predicted = (labels || gt.is_some())
                                .then(|| probabilities.argmax_at(frame.width(), frame.height()));
                            if let (Some(gt), Some(predicted)) = (gt, &predicted) {
                                confusion
                                    .get_or_insert_with(|| ConfusionMatrix::new(classes, void))
                                    .add_images(&gt, predicted)
                                    .map_err(PipelineError::Truth)?;
                            }
                            let started = std::time::Instant::now();
                            let fused = map
                                .integrate_anchored(
                                    id,
                                    anchor,
                                    &world_from_keyframe,
                                    &frame,
                                    &camera,
                                    &probabilities,
                                )
                                .map(|_| predicted.filter(|_| labels))
                                .map_err(PipelineError::from);
                            fuse_us = started.elapsed().as_micros() as u64;
                            segmenter.recycle(probabilities);
                            fused
                        };
                        let result = segment_and_fuse();
                        let sent = result_tx.send(WorkerResult {
                            observation: id,
                            frame: frame_index,
                            result,
                            segment_us,
                            fuse_us,
                        });
                        // The pipeline that would read the result is gone: nothing is left
                        // to do for it.
                        if sent.is_err() {
                            break;
                        }
                    }
                    Job::Reanchor(world_from_keyframe) => {
                        let moved = map.reanchor(&world_from_keyframe);
                        tracing::debug!("re-anchored {moved} observations");
                    }
                    Job::Save(path, reply) => {
                        let saved = map.save(&path);
                        if reply.send(saved).is_err() {
                            // The checkpoint that asked stopped waiting: nothing to report to.
                            tracing::debug!(
                                "{}: saved for a checkpoint no longer waiting",
                                path.display()
                            );
                        }
                    }
                }
            }
            WorkerOutput { map, confusion }
        })
        .map_err(|source| PipelineError::Spawn {
            what: "segmentation worker",
            source,
        })
}

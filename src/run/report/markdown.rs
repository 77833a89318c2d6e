//! `report.md`: the run's report as markdown for people ([`RunReport::to_markdown`]).

use super::RunReport;

fn fmt_m(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{:.2} cm", x * 100.0))
}

fn fmt_pct(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{:.1} %", x * 100.0))
}

fn fmt_ms(v: Option<f64>, digits: usize) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.digits$}"))
}

impl RunReport {
    /// `report.md`: the headline figures as a table, what the pictures show, the notes, and
    /// every frame skipped, left out or lost.
    pub fn to_markdown(&self) -> String {
        let s = &self.summary;
        let t = &self.timing;
        let mut md = format!(
            "# pvmap run\n\nSequence `{}`, segmenter `{}`.\n\n\
             | | |\n|---|---|\n\
             | frames / tracked / lost / skipped | {} / {} / {} / {} |\n\
             | keyframes / loop closures / relocalisations | {} / {} / {} |\n\
             | pose-graph solves after loop closures certified globally optimal | {} of {} |\n\
             | wall time | {:.1} s ({:.1} frames/s) |\n\
             | ATE RMSE | {} |\n| RPE over 1 s (median) | {} |\n\
             | 2D mIoU (keyframes, classes present) | {} |\n| 3D mIoU (classes present) | {} |\n\
             | 3D mIoU over observed surfaces / completeness | {} / {} |\n\
             | voxels | {} |\n| mesh (`mesh.ply`): vertices / triangles | {} |\n\
             | keyframes segmented / delayed | {} / {} |\n\
             | per frame: load / track; per keyframe: segment / fuse | {} / {:.1} ms; {:.0} / {:.0} ms |\n\n\
             Pictures: `trajectory.png` (from above: ground truth grey, estimate green → red with \
             its ATE error; the bar is 1 m), `map.png` (the map's voxels in label colours from a \
             virtual camera, with a legend of the classes present by their share of the voxels), \
             `mesh.png` (`mesh.ply` from the same camera, lit from it, the legend by vertices), `confusion.png` (rows: truth, columns: prediction, over the classes \
             listed in report.json).\n\n",
            s.sequence,
            s.segmenter,
            s.frames,
            s.tracked,
            s.lost,
            s.skipped_frames,
            s.keyframes,
            s.loop_closures,
            self.tracking.relocalisations,
            s.certified_solves,
            s.certified_solves + s.uncertified_solves,
            s.wall_s,
            s.frames_per_s,
            fmt_m(self.tracking.trajectory.ate_rmse_m),
            fmt_m(self.tracking.trajectory.rpe_median_m),
            fmt_pct(self.segmentation.scores_2d.mean_iou_present),
            fmt_pct(self.map.scores_3d.mean_iou_3d_present),
            fmt_pct(self.map.scores_3d.mean_iou_3d_observed),
            fmt_pct(self.map.scores_3d.completeness),
            self.map.voxels,
            self.map.mesh.as_ref().map_or("not written".into(), |m| format!(
                "{} / {} ({:.1} s)",
                m.vertices, m.triangles, m.build_s
            )),
            self.segmentation.segmented_keyframes,
            self.segmentation.delayed_keyframes,
            fmt_ms(t.load_ms_per_frame, 1),
            t.push_ms_per_frame,
            t.segment_ms_per_keyframe,
            t.fuse_ms_per_keyframe,
        );
        for n in self.notes.iter().chain(&self.segmentation.failed_keyframes) {
            md.push_str(&format!("- {n}\n"));
        }
        for n in &self.skipped {
            md.push_str(&format!("- skipped {n}\n"));
        }
        for e in &self.skipped_entries {
            md.push_str(&format!("- left out of the sequence: {}\n", e.reason));
        }
        for r in &self.lost_frames {
            md.push_str(&if r.first == r.last {
                format!(
                    "- frame {} (t = {:.3} s) lost: {}\n",
                    r.first, r.first_timestamp_s, r.reason
                )
            } else {
                format!(
                    "- frames {}–{} (from t = {:.3} s) lost: {}\n",
                    r.first, r.last, r.first_timestamp_s, r.reason
                )
            });
        }
        md
    }
}

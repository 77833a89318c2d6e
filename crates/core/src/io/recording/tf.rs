//! Ground truth from a recording's transform tree (`/tf`, `/tf_static`): the pose of the
//! camera's frame in the root of its tree, composed along the chain of parents, each
//! time-varying link interpolated at the frame's time.
//!
//! Frame names are compared without a leading `/` (ROS 1's tf wrote one, tf2 does not).

use std::collections::HashMap;

use super::messages::Transform;
use crate::se3::{pose_from_tum, Se3};
use crate::trajectory::{StampedPose, Trajectory};

/// The longest gap between two samples of a moving link that is interpolated over, in
/// seconds (motion capture publishes at 100–300 Hz; a gap of a tenth of a second is a
/// dropout, not motion to guess across).
pub(crate) const MAX_LINK_GAP_S: f64 = 0.1;

/// Chains longer than this are taken to be cycles.
const MAX_DEPTH: usize = 64;

fn name(frame: &str) -> &str {
    frame.trim_start_matches('/')
}

/// How a child frame hangs from its parent.
enum Link {
    Fixed(Se3),
    Moving(Trajectory),
}

/// The transform tree: each child frame's parent and link.
pub(crate) struct TfTree {
    links: HashMap<String, (String, Link)>,
}

impl TfTree {
    /// The tree of `moving` (`/tf`) and `fixed` (`/tf_static`) transforms. A transform whose
    /// quaternion is not a rotation is left out; a later parent for a child replaces an
    /// earlier one only for fixed links (tf allows one parent per child).
    pub(crate) fn new(moving: &[Transform], fixed: &[Transform]) -> Self {
        let pose = |t: &Transform| {
            let [x, y, z] = t.translation;
            let [qx, qy, qz, qw] = t.rotation;
            pose_from_tum([x, y, z, qx, qy, qz, qw]).ok()
        };
        let mut samples: HashMap<String, (String, Vec<StampedPose>)> = HashMap::new();
        for t in moving {
            let Some(p) = pose(t) else { continue };
            let entry = samples
                .entry(name(&t.child).to_string())
                .or_insert_with(|| (name(&t.parent).to_string(), Vec::new()));
            if entry.0 == name(&t.parent) && t.stamp_s.is_finite() {
                entry.1.push(StampedPose {
                    timestamp_s: t.stamp_s,
                    world_from_camera: p,
                });
            }
        }
        let mut links = HashMap::new();
        for (child, (parent, mut poses)) in samples {
            poses.sort_by(|a, b| a.timestamp_s.total_cmp(&b.timestamp_s));
            poses.dedup_by(|b, a| b.timestamp_s <= a.timestamp_s);
            if let Ok(trajectory) = Trajectory::new(poses) {
                links.insert(child, (parent, Link::Moving(trajectory)));
            }
        }
        for t in fixed {
            if let Some(p) = pose(t) {
                links.insert(
                    name(&t.child).to_string(),
                    (name(&t.parent).to_string(), Link::Fixed(p)),
                );
            }
        }
        Self { links }
    }

    /// Whether `frame` hangs from anything.
    pub(crate) fn has(&self, frame: &str) -> bool {
        self.links.contains_key(name(frame))
    }

    /// `root_from_frame` at `time_s`, and the root's name; `None` where a moving link has no
    /// samples within [`MAX_LINK_GAP_S`] around the time, or the chain is a cycle.
    pub(crate) fn root_from<'a>(&'a self, frame: &'a str, time_s: f64) -> Option<(Se3, &'a str)> {
        let mut pose = Se3::identity();
        let mut current = name(frame);
        for _ in 0..MAX_DEPTH {
            let Some((parent, link)) = self.links.get(current) else {
                return Some((pose, current));
            };
            let parent_from_child = match link {
                Link::Fixed(p) => *p,
                Link::Moving(trajectory) => trajectory.interpolate(time_s, MAX_LINK_GAP_S)?,
            };
            pose = parent_from_child * pose;
            current = parent;
        }
        None
    }

    /// The trajectory of `frame` in its root at each of `times_s` (increasing) where it is
    /// known; `None` if it is known at none.
    pub(crate) fn trajectory(&self, frame: &str, times_s: &[f64]) -> Option<Trajectory> {
        if !self.has(frame) {
            return None;
        }
        let poses: Vec<StampedPose> = times_s
            .iter()
            .filter_map(|&t| {
                self.root_from(frame, t).map(|(p, _)| StampedPose {
                    timestamp_s: t,
                    world_from_camera: p,
                })
            })
            .collect();
        if poses.is_empty() {
            return None;
        }
        Trajectory::new(poses).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn transform(t: f64, parent: &str, child: &str, xyz: [f64; 3], q: [f64; 4]) -> Transform {
        Transform {
            stamp_s: t,
            parent: parent.into(),
            child: child.into(),
            translation: xyz,
            rotation: q,
        }
    }

    /// A moving link composed with a fixed one gives `world_from_link * link_from_camera`,
    /// interpolated halfway between samples; outside the samples there is no pose.
    #[test]
    fn chain_composes_and_interpolates() {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let moving = [
            transform(1.0, "/world", "/rig", [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
            transform(
                1.05,
                "/world",
                "/rig",
                [1.0, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
            ),
        ];
        // camera 0.5 m above the rig, turned 90° about z.
        let fixed = [transform(
            0.0,
            "rig",
            "camera",
            [0.0, 0.0, 0.5],
            [0.0, 0.0, s, s],
        )];
        let tree = TfTree::new(&moving, &fixed);
        let (pose, root) = tree.root_from("camera", 1.025).unwrap();
        assert_eq!(root, "world");
        let expected = nalgebra::Isometry3::from_parts(
            Translation3::new(0.5, 0.0, 0.5),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
        );
        assert!(
            (pose.to_homogeneous() - expected.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        assert!(tree.root_from("camera", 2.0).is_none());
        let trajectory = tree.trajectory("/camera", &[0.5, 1.0, 1.05]).unwrap();
        assert_eq!(trajectory.len(), 2);
        assert!(tree.trajectory("other", &[1.0]).is_none());
    }

    /// A cycle in the tree gives no pose rather than looping.
    #[test]
    fn cycles_end() {
        let q = [0.0, 0.0, 0.0, 1.0];
        let fixed = [
            transform(0.0, "a", "b", [0.0; 3], q),
            transform(0.0, "b", "a", [0.0; 3], q),
        ];
        assert!(TfTree::new(&[], &fixed).root_from("a", 0.0).is_none());
    }
}

//! Handheld-like camera trajectories through a scene's free space.
//!
//! A closed (or back-and-forth) Catmull–Rom spline through seeded waypoints carries the camera
//! at a constant path speed, slowed wherever the heading would turn faster than the configured
//! angular rate; the camera looks across the room, past its centre, at the furniture on the far side with a
//! slight downward pitch; a sum of sinusoids adds small high-frequency jitter. Poses follow
//! the pvmap convention `world_from_camera` with the camera's optical frame (x right, y down,
//! z forward); the world is z up.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::geometry::Aabb;
use crate::rng::Rng;

/// Which path to fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrajectoryKind {
    /// A loop around the room, repeated: revisits places, for loop closure.
    Loop,
    /// Back and forth along the room's long axis, looking at one side.
    Sweep,
    /// The loop with hard stretches: a fast spin, a blank stretch of ceiling, and a stretch too
    /// close to a wall for the sensor's minimum range.
    Hard,
    /// Fast rotation, as in TUM fr1/rpy and fr1/360: the loop at half speed with yaw, pitch
    /// and roll swinging so that the camera turns at 60–100 °/s most of the time
    /// ([`FAST_ROTATION_SWINGS`]).
    FastRotation,
}

/// The swings of [`TrajectoryKind::FastRotation`]: (amplitude in degrees, frequency in Hz) of
/// yaw, pitch and roll. Their peak rates, 2π·A·f, are 88, 52 and 44 °/s.
pub const FAST_ROTATION_SWINGS: [(f64, f64); 3] = [(35.0, 0.4), (15.0, 0.55), (10.0, 0.7)];

impl TrajectoryKind {
    /// Parses `loop`, `sweep`, `hard`, `fast-rotation`.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "loop" => Some(Self::Loop),
            "sweep" => Some(Self::Sweep),
            "hard" => Some(Self::Hard),
            "fast-rotation" => Some(Self::FastRotation),
            _ => None,
        }
    }
}

/// Motion limits and jitter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionConfig {
    /// Path speed, m/s (TUM fr1: about 0.4).
    pub speed_mps: f64,
    /// Largest rate of turn of the smooth path, degrees per second (TUM fr1: up to about 40).
    pub max_angular_rate_dps: f64,
    /// Camera pitch below the horizon, degrees.
    pub pitch_down_deg: f64,
    /// Jitter amplitude of position, metres (per axis, summed over components).
    pub jitter_position_m: f64,
    /// Jitter amplitude of rotation, degrees.
    pub jitter_rotation_deg: f64,
    /// Highest jitter frequency, Hz.
    pub jitter_max_frequency_hz: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            speed_mps: 0.4,
            max_angular_rate_dps: 40.0,
            pitch_down_deg: 12.0,
            jitter_position_m: 0.002,
            jitter_rotation_deg: 0.25,
            jitter_max_frequency_hz: 3.0,
        }
    }
}

impl MotionConfig {
    /// The largest speed the jitter alone can add, m/s (√3 axes × amplitude × 2π f_max).
    pub fn jitter_speed_bound_mps(&self) -> f64 {
        3f64.sqrt() * self.jitter_position_m * std::f64::consts::TAU * self.jitter_max_frequency_hz
    }

    /// The largest angular rate the jitter alone can add, degrees per second.
    pub fn jitter_angular_bound_dps(&self) -> f64 {
        3f64.sqrt()
            * self.jitter_rotation_deg
            * std::f64::consts::TAU
            * self.jitter_max_frequency_hz
    }
}

/// Number of jitter sinusoids per axis.
const JITTER_COMPONENTS: usize = 3;

/// A pose from a position, heading (yaw about z, radians) and pitch (radians, positive up).
pub fn look_pose(position: Vector3<f64>, yaw: f64, pitch: f64) -> Isometry3<f64> {
    let forward = Vector3::new(
        pitch.cos() * yaw.cos(),
        pitch.cos() * yaw.sin(),
        pitch.sin(),
    );
    let right = forward.cross(&Vector3::z()).normalize();
    let down = forward.cross(&right);
    let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[right, down, forward]));
    Isometry3::from_parts(
        Translation3::from(position),
        UnitQuaternion::from_rotation_matrix(&rotation),
    )
}

fn catmull_rom(
    p0: &Vector3<f64>,
    p1: &Vector3<f64>,
    p2: &Vector3<f64>,
    p3: &Vector3<f64>,
    t: f64,
) -> Vector3<f64> {
    let t2 = t * t;
    let t3 = t2 * t;
    (p1 * 2.0
        + (p2 - p0) * t
        + (p0 * 2.0 - p1 * 5.0 + p2 * 4.0 - p3) * t2
        + (p1 * 3.0 - p0 - p2 * 3.0 + p3) * t3)
        * 0.5
}

/// A dense polyline of (position, yaw) along the smooth path.
struct Path {
    points: Vec<(Vector3<f64>, f64)>,
    /// Cumulative arc length at each point.
    arc: Vec<f64>,
}

impl Path {
    fn from_waypoints(waypoints: &[(Vector3<f64>, f64)], closed: bool) -> Self {
        let n = waypoints.len();
        let segments = if closed { n } else { n - 1 };
        let mut points = Vec::new();
        const SAMPLES: usize = 200;
        let get = |i: isize| -> (Vector3<f64>, f64) {
            if closed {
                waypoints[i.rem_euclid(n as isize) as usize]
            } else {
                waypoints[i.clamp(0, n as isize - 1) as usize]
            }
        };
        // Yaw is unwrapped so the spline never turns the long way round.
        let mut yaws: Vec<f64> = Vec::with_capacity(n + 3);
        for i in -1..=(segments as isize + 1) {
            let y = get(i).1;
            let y = match yaws.last() {
                Some(&prev) => prev + wrap_angle(y - prev),
                None => y,
            };
            yaws.push(y);
        }
        for s in 0..segments {
            let i = s as isize;
            let (p0, p1, p2, p3) = (get(i - 1).0, get(i).0, get(i + 1).0, get(i + 2).0);
            let (y0, y1, y2, y3) = (yaws[s], yaws[s + 1], yaws[s + 2], yaws[s + 3]);
            for k in 0..SAMPLES {
                let t = k as f64 / SAMPLES as f64;
                let p = catmull_rom(&p0, &p1, &p2, &p3, t);
                let y = catmull_rom(
                    &Vector3::new(y0, 0.0, 0.0),
                    &Vector3::new(y1, 0.0, 0.0),
                    &Vector3::new(y2, 0.0, 0.0),
                    &Vector3::new(y3, 0.0, 0.0),
                    t,
                )
                .x;
                points.push((p, y));
            }
        }
        points.push(if closed {
            (get(0).0, yaws[segments + 1])
        } else {
            (get(n as isize - 1).0, yaws[segments + 1])
        });
        let mut arc = vec![0.0];
        for w in points.windows(2) {
            let last = arc.last().copied().unwrap_or(0.0);
            arc.push(last + (w[1].0 - w[0].0).norm());
        }
        Self { points, arc }
    }

    fn length(&self) -> f64 {
        self.arc.last().copied().unwrap_or(0.0)
    }

    /// Position and yaw at arc length `s` (clamped).
    fn at(&self, s: f64) -> (Vector3<f64>, f64) {
        let s = s.clamp(0.0, self.length());
        let i = self
            .arc
            .partition_point(|&a| a < s)
            .clamp(1, self.points.len() - 1);
        let (a0, a1) = (self.arc[i - 1], self.arc[i]);
        let alpha = if a1 > a0 { (s - a0) / (a1 - a0) } else { 0.0 };
        let (p0, y0) = self.points[i - 1];
        let (p1, y1) = self.points[i];
        (p0 + (p1 - p0) * alpha, y0 + (y1 - y0) * alpha)
    }
}

fn wrap_angle(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Waypoints on a loop inside `free`, each looking outward from the centre.
fn loop_waypoints(free: &Aabb, rng: &mut Rng) -> Vec<(Vector3<f64>, f64)> {
    let c = free.centre().cast::<f64>();
    let half = ((free.max - free.min) * 0.5).cast::<f64>();
    let count = 8;
    (0..count)
        .map(|k| {
            let angle = std::f64::consts::TAU * k as f64 / count as f64;
            let r = rng.range(0.75, 0.95);
            let z = rng.range(f64::from(free.min.z), f64::from(free.max.z));
            let p = Vector3::new(
                c.x + half.x * r * angle.cos(),
                c.y + half.y * r * angle.sin(),
                z,
            );
            // Look across the room, past its centre and ahead along the direction of travel,
            // so views hold the furniture on the far side at 1.5–4 m.
            (p, angle + std::f64::consts::PI + 0.7 + rng.range(-0.2, 0.2))
        })
        .collect()
}

fn sweep_waypoints(free: &Aabb, rng: &mut Rng) -> Vec<(Vector3<f64>, f64)> {
    let (min, max) = (free.min.cast::<f64>(), free.max.cast::<f64>());
    let along_x = max.x - min.x >= max.y - min.y;
    let count = 6;
    (0..count)
        .map(|k| {
            let f = k as f64 / (count - 1) as f64;
            let z = rng.range(min.z, max.z);
            if along_x {
                (
                    Vector3::new(
                        min.x + (max.x - min.x) * f,
                        min.y + 0.2 * (max.y - min.y),
                        z,
                    ),
                    std::f64::consts::FRAC_PI_2 + rng.range(-0.3, 0.3),
                )
            } else {
                (
                    Vector3::new(
                        min.x + 0.2 * (max.x - min.x),
                        min.y + (max.y - min.y) * f,
                        z,
                    ),
                    std::f64::consts::PI + rng.range(-0.3, 0.3),
                )
            }
        })
        .collect()
}

/// Distance from a point along a unit direction to the first surface, if any.
pub type Raycast<'a> = &'a (dyn Fn(&Vector3<f64>, &Vector3<f64>) -> Option<f64> + Sync);

/// Generates `frames` poses at `frame_rate_hz` for `kind` through `free` space; `raycast`
/// finds surfaces for the hard case that approaches one.
#[allow(clippy::too_many_arguments)]
pub fn generate(
    kind: TrajectoryKind,
    free: &Aabb,
    interior: &Aabb,
    frames: usize,
    frame_rate_hz: f64,
    motion: &MotionConfig,
    seed: u64,
    raycast: Raycast<'_>,
) -> Vec<Isometry3<f64>> {
    let mut rng = Rng::stream(seed, 0x7EA7);
    let (waypoints, closed) = match kind {
        TrajectoryKind::Loop | TrajectoryKind::Hard | TrajectoryKind::FastRotation => {
            (loop_waypoints(free, &mut rng), true)
        }
        TrajectoryKind::Sweep => {
            let mut w = sweep_waypoints(free, &mut rng);
            let back: Vec<_> = w.iter().rev().skip(1).take(w.len() - 2).copied().collect();
            w.extend(back);
            (w, true)
        }
    };
    let path = Path::from_waypoints(&waypoints, closed);
    let dt = 1.0 / frame_rate_hz;
    let max_turn = motion.max_angular_rate_dps.to_radians() * dt;
    let pitch = -motion.pitch_down_deg.to_radians();

    // Jitter: per axis, JITTER_COMPONENTS sinusoids with random frequency and phase whose
    // amplitudes sum to the configured amplitude.
    let mut jitter = |amplitude: f64| -> Vec<(f64, f64, f64)> {
        (0..3 * JITTER_COMPONENTS)
            .map(|_| {
                let f = rng.range(0.5, motion.jitter_max_frequency_hz);
                (
                    amplitude / JITTER_COMPONENTS as f64,
                    f,
                    rng.range(0.0, std::f64::consts::TAU),
                )
            })
            .collect()
    };
    let position_jitter = jitter(motion.jitter_position_m);
    let rotation_jitter = jitter(motion.jitter_rotation_deg.to_radians());
    let eval = |terms: &[(f64, f64, f64)], axis: usize, t: f64| -> f64 {
        terms[axis * JITTER_COMPONENTS..(axis + 1) * JITTER_COMPONENTS]
            .iter()
            .map(|(a, f, phase)| a * (std::f64::consts::TAU * f * t + phase).sin())
            .sum()
    };

    let length = path.length().max(1e-9);
    let mut s = 0.0;
    let mut poses = Vec::with_capacity(frames);
    let (mut prev_yaw, mut spin) = (path.at(0.0).1, 0.0);
    for i in 0..frames {
        let t = i as f64 * dt;
        let (mut position, yaw) = path.at(s % length);
        let mut yaw = yaw + spin;
        let mut frame_pitch = pitch;
        if kind == TrajectoryKind::Hard {
            let phase = i as f64 / frames.max(1) as f64;
            if (0.2..0.27).contains(&phase) {
                // Fast spin: 120°/s on top of the path.
                spin += 120f64.to_radians() * dt;
                yaw += 120f64.to_radians() * dt;
            } else if let Some(w) = stretch_weight(phase, 0.45, 0.55) {
                // Blank stretch: tilt up at the bare ceiling.
                frame_pitch = pitch + w * (80f64.to_radians() - pitch);
            } else if let Some(w) = stretch_weight(phase, 0.7, 0.8) {
                // Too close: turn to the nearest wall and glide to 0.25 m from the first
                // surface in that direction (the wall, or furniture in front of it).
                let wall_yaw = nearest_wall_yaw(&position, interior);
                let ahead = Vector3::new(wall_yaw.cos(), wall_yaw.sin(), 0.0);
                let distance = raycast(&position, &ahead).unwrap_or(0.25);
                position += ahead * ((distance - TOO_CLOSE_M).max(0.0) * w);
                yaw += w * wrap_angle(wall_yaw - yaw);
            }
        }
        let mut roll = 0.0;
        if kind == TrajectoryKind::FastRotation {
            let swing = |(amplitude, frequency): (f64, f64), phase: f64| {
                amplitude.to_radians() * (std::f64::consts::TAU * frequency * t + phase).sin()
            };
            yaw += swing(FAST_ROTATION_SWINGS[0], 0.0);
            frame_pitch += swing(FAST_ROTATION_SWINGS[1], 1.0);
            roll = swing(FAST_ROTATION_SWINGS[2], 2.0);
        }
        let jittered = Vector3::new(
            position.x + eval(&position_jitter, 0, t),
            position.y + eval(&position_jitter, 1, t),
            position.z + eval(&position_jitter, 2, t),
        );
        let base = look_pose(jittered, yaw, frame_pitch);
        let shake = UnitQuaternion::from_euler_angles(
            eval(&rotation_jitter, 0, t),
            eval(&rotation_jitter, 1, t),
            eval(&rotation_jitter, 2, t),
        ) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll);
        poses.push(Isometry3::from_parts(
            base.translation,
            base.rotation * shake,
        ));

        // Advance along the path: full speed unless the heading would turn too fast.
        let speed = if kind == TrajectoryKind::FastRotation {
            0.5 * motion.speed_mps
        } else {
            motion.speed_mps
        };
        let mut step = speed * dt;
        for _ in 0..20 {
            let next_yaw = path.at((s + step) % length).1;
            if wrap_angle(next_yaw - prev_yaw).abs() <= max_turn {
                break;
            }
            step *= 0.5;
        }
        s += step;
        prev_yaw = path.at(s % length).1;
    }
    poses
}

/// Inside `[start, end)` of the run, a weight that eases from 0 to 1 over the first quarter of
/// the stretch and back over the last quarter; `None` outside it.
fn stretch_weight(phase: f64, start: f64, end: f64) -> Option<f64> {
    if !(start..end).contains(&phase) {
        return None;
    }
    let x = (phase - start) / (end - start);
    let ramp = (x.min(1.0 - x) * 4.0).min(1.0);
    Some(ramp * ramp * (3.0 - 2.0 * ramp))
}

/// How near the hard case brings the camera to a surface, metres (below the Kinect's 0.4 m
/// minimum range, so depth vanishes).
pub const TOO_CLOSE_M: f64 = 0.25;

/// The yaw that faces the wall nearest to `p`.
fn nearest_wall_yaw(p: &Vector3<f64>, interior: &Aabb) -> f64 {
    let (min, max) = (interior.min.cast::<f64>(), interior.max.cast::<f64>());
    let options = [
        (p.x - min.x, std::f64::consts::PI),
        (max.x - p.x, 0.0),
        (p.y - min.y, -std::f64::consts::FRAC_PI_2),
        (max.y - p.y, std::f64::consts::FRAC_PI_2),
    ];
    options
        .iter()
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map_or(0.0, |o| o.1)
}

/// A raycast against the walls of `interior` only (for scenes without furniture, and tests).
pub fn interior_raycast(
    interior: Aabb,
) -> impl Fn(&Vector3<f64>, &Vector3<f64>) -> Option<f64> + Sync {
    move |p: &Vector3<f64>, d: &Vector3<f64>| {
        let (min, max) = (interior.min.cast::<f64>(), interior.max.cast::<f64>());
        (0..3)
            .filter(|&k| d[k] != 0.0)
            .map(|k| ((if d[k] > 0.0 { max[k] } else { min[k] }) - p[k]) / d[k])
            .filter(|t| *t > 0.0)
            .min_by(f64::total_cmp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Vec3;

    fn free() -> Aabb {
        Aabb {
            min: Vec3::new(1.0, 1.0, 1.0),
            max: Vec3::new(4.0, 3.0, 1.8),
        }
    }

    fn interior() -> Aabb {
        Aabb {
            min: Vec3::zeros(),
            max: Vec3::new(5.0, 4.0, 2.6),
        }
    }

    /// A camera facing +x with z up has its optical axis along +x, image right along −y and
    /// image down along −z.
    #[test]
    fn look_pose_axes() {
        let pose = look_pose(Vector3::zeros(), 0.0, 0.0);
        let r = pose.rotation.to_rotation_matrix();
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((r * Vector3::x() + Vector3::y()).norm() < 1e-12);
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-12);
    }

    /// Speeds and angular rates stay within the configured bounds (plus the jitter's own).
    #[test]
    fn motion_within_bounds() {
        let motion = MotionConfig::default();
        for kind in [TrajectoryKind::Loop, TrajectoryKind::Sweep] {
            let poses = generate(
                kind,
                &free(),
                &interior(),
                900,
                30.0,
                &motion,
                7,
                &interior_raycast(interior()),
            );
            let speed_bound = motion.speed_mps + motion.jitter_speed_bound_mps();
            let rate_bound = motion.max_angular_rate_dps + motion.jitter_angular_bound_dps();
            let (mut max_speed, mut max_rate, mut travelled) = (0.0f64, 0.0f64, 0.0);
            for w in poses.windows(2) {
                let d = (w[1].translation.vector - w[0].translation.vector).norm();
                travelled += d;
                max_speed = max_speed.max(d * 30.0);
                max_rate = max_rate.max(w[0].rotation.angle_to(&w[1].rotation).to_degrees() * 30.0);
            }
            assert!(
                max_speed <= speed_bound * 1.01,
                "{kind:?}: {max_speed} m/s > {speed_bound}"
            );
            assert!(
                max_rate <= rate_bound * 1.05,
                "{kind:?}: {max_rate}°/s > {rate_bound}"
            );
            // 30 s at up to 0.4 m/s: a real walk, not standing still.
            assert!(travelled > 4.0, "{kind:?}: only {travelled} m");
            for p in &poses {
                let v = p.translation.vector;
                assert!(
                    v.x > 0.9 && v.x < 4.1 && v.y > 0.9 && v.y < 3.1,
                    "{kind:?} leaves free space: {v:?}"
                );
            }
        }
    }

    /// Fast rotation turns the camera at TUM fr1/rpy rates: a median angular rate of 50–100 °/s,
    /// never above the swings' and the path's peaks summed, and it stays in free space.
    #[test]
    fn fast_rotation_turns_fast() {
        let motion = MotionConfig::default();
        let poses = generate(
            TrajectoryKind::FastRotation,
            &free(),
            &interior(),
            900,
            30.0,
            &motion,
            7,
            &interior_raycast(interior()),
        );
        let mut rates: Vec<f64> = poses
            .windows(2)
            .map(|w| w[0].rotation.angle_to(&w[1].rotation).to_degrees() * 30.0)
            .collect();
        rates.sort_by(f64::total_cmp);
        let median = rates[rates.len() / 2];
        let peak_bound: f64 = FAST_ROTATION_SWINGS
            .iter()
            .map(|(a, f)| std::f64::consts::TAU * a * f)
            .sum::<f64>()
            + motion.max_angular_rate_dps
            + motion.jitter_angular_bound_dps();
        assert!((50.0..=100.0).contains(&median), "median {median}°/s");
        assert!(
            rates[rates.len() - 1] <= peak_bound,
            "{} > {peak_bound}",
            rates[rates.len() - 1]
        );
        assert!(poses
            .iter()
            .all(|p| free().contains(&p.translation.vector.cast::<f32>())));
    }

    /// The loop returns near its start: a 900-frame loop revisits places.
    #[test]
    fn loop_revisits() {
        let poses = generate(
            TrajectoryKind::Loop,
            &free(),
            &interior(),
            1800,
            30.0,
            &MotionConfig::default(),
            3,
            &interior_raycast(interior()),
        );
        let start = poses[0].translation.vector;
        let closest_later = poses[300..]
            .iter()
            .map(|p| (p.translation.vector - start).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(closest_later < 0.1, "{closest_later}");
    }

    /// The hard trajectory spins faster than the limit and gets within 0.3 m of a wall.
    #[test]
    fn hard_cases_happen() {
        let motion = MotionConfig::default();
        let poses = generate(
            TrajectoryKind::Hard,
            &free(),
            &interior(),
            900,
            30.0,
            &motion,
            7,
            &interior_raycast(interior()),
        );
        let max_rate = poses
            .windows(2)
            .map(|w| w[0].rotation.angle_to(&w[1].rotation).to_degrees() * 30.0)
            .fold(0.0, f64::max);
        assert!(max_rate > 100.0, "{max_rate}");
        let closest_wall = poses
            .iter()
            .map(|p| {
                let v = p.translation.vector;
                v.x.min(5.0 - v.x).min(v.y).min(4.0 - v.y)
            })
            .fold(f64::INFINITY, f64::min);
        assert!(closest_wall < 0.3, "{closest_wall}");
    }
}

//! A TF tree over a whole bag: each frame's pose in its parent's, static (`/tf_static`) or sampled
//! in time (`/tf`), looked up at a scan's stamp by interpolation (translation linearly, rotation by
//! slerp), the way `tf2` does — but offline, with every sample of the bag in hand.
//!
//! Choices: a stamp outside a frame's sampled interval is an extrapolation error (tf2's rule; the
//! reader skips and counts such scans) — except within [`EDGE_SLACK_NS`] of either end, where the
//! end sample is used (a scan stamped a hair before the first TF of a bag would otherwise be lost);
//! a stamp equal to a sample's returns that sample exactly, so a bag written from poses gives them
//! back bit for bit. A frame published under two parents keeps the first (a tree, as tf2 requires),
//! and the conflict is reported.

use std::collections::HashMap;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use super::msgs::Transform;
use crate::scan::Pose2;

/// Stamps this close to the ends of a frame's samples use the end sample (10 ms).
pub const EDGE_SLACK_NS: i64 = 10_000_000;

/// Most frames between a scan's frame and the fixed frame (a deeper chain is a loop).
const MAX_DEPTH: usize = 64;

/// A transform as an isometry; the quaternion is normalised (a zero quaternion is the identity).
pub fn isometry(t: &Transform) -> Isometry3<f64> {
    let [x, y, z, w] = t.rotation;
    let q = Quaternion::new(w, x, y, z);
    let r = if q.norm() > 0.0 && q.norm().is_finite() {
        UnitQuaternion::from_quaternion(q)
    } else {
        UnitQuaternion::identity()
    };
    Isometry3::from_parts(
        Translation3::new(t.translation[0], t.translation[1], t.translation[2]),
        r,
    )
}

/// The planar pose of an isometry: its translation's x, y and the heading of its x axis.
pub fn pose2(iso: &Isometry3<f64>) -> Pose2 {
    let t = iso.translation.vector;
    let (_, _, yaw) = iso.rotation.euler_angles();
    Pose2::new(t.x, t.y, yaw)
}

/// Time-ordered samples of one transform, or a static one.
#[derive(Debug, Clone, Default)]
pub struct Track {
    /// `(stamp ns, transform)`, sorted by stamp once [`Track::seal`]ed.
    samples: Vec<(i64, Isometry3<f64>)>,
    statik: Option<Isometry3<f64>>,
}

/// Why a lookup failed.
#[derive(Debug, Clone, PartialEq)]
pub enum LookupError {
    /// The stamp lies outside the samples of the edge `child` (`first`..`last`, ns).
    Extrapolation {
        /// The frame whose samples do not cover the stamp.
        child: String,
        /// Its first sample, ns.
        first: i64,
        /// Its last sample, ns.
        last: i64,
    },
    /// No chain of transforms joins the two frames.
    NoPath {
        /// The frame asked for.
        from: String,
        /// The frame it should be expressed in.
        to: String,
    },
}

impl Track {
    /// Add a sample.
    pub fn push(&mut self, stamp_ns: i64, t: Isometry3<f64>) {
        self.samples.push((stamp_ns, t));
    }

    /// Sort the samples by stamp (stable: of equal stamps the last written wins at lookup).
    pub fn seal(&mut self) {
        self.samples.sort_by_key(|s| s.0);
    }

    /// Number of samples (0 for a static transform).
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Is it empty (no samples and not static)?
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty() && self.statik.is_none()
    }

    /// The transform at `t`: exact at a sample, interpolated between two, the end sample within
    /// [`EDGE_SLACK_NS`] of an end, an error beyond. `name` is for the error.
    pub fn at(&self, t: i64, name: &str) -> Result<Isometry3<f64>, LookupError> {
        if let Some(s) = self.statik {
            return Ok(s);
        }
        let s = &self.samples;
        let (first, last) = (s.first().map_or(0, |f| f.0), s.last().map_or(0, |l| l.0));
        let beyond = || LookupError::Extrapolation {
            child: name.to_owned(),
            first,
            last,
        };
        if s.is_empty() {
            return Err(beyond());
        }
        // The last sample at or before t.
        let k = s.partition_point(|x| x.0 <= t);
        if k == 0 {
            return if first - t <= EDGE_SLACK_NS {
                Ok(s[0].1)
            } else {
                Err(beyond())
            };
        }
        let (t0, a) = s[k - 1];
        if t0 == t {
            return Ok(a);
        }
        if k == s.len() {
            return if t - last <= EDGE_SLACK_NS {
                Ok(a)
            } else {
                Err(beyond())
            };
        }
        let (t1, b) = s[k];
        let w = (t - t0) as f64 / (t1 - t0) as f64;
        let tr = a.translation.vector.lerp(&b.translation.vector, w);
        let rot = a
            .rotation
            .try_slerp(&b.rotation, w, 1e-12)
            .unwrap_or(if w < 0.5 { a.rotation } else { b.rotation });
        Ok(Isometry3::from_parts(tr.into(), rot))
    }
}

/// The TF tree of a bag.
#[derive(Debug, Default)]
pub struct TfTree {
    /// Per child frame: (parent frame, its track).
    edges: HashMap<String, (String, Track)>,
    /// Transforms dropped because their child already had another parent: `(child, parent)`.
    pub conflicts: Vec<(String, String)>,
}

impl TfTree {
    /// Add one transform (static: from `/tf_static`, valid at every time).
    pub fn add(&mut self, parent: &str, child: &str, stamp_ns: i64, t: &Transform, statik: bool) {
        let parent = parent.trim_start_matches('/');
        let child = child.trim_start_matches('/');
        let e = self
            .edges
            .entry(child.to_owned())
            .or_insert_with(|| (parent.to_owned(), Track::default()));
        if e.0 != parent {
            if !self.conflicts.iter().any(|(c, _)| c == child) {
                self.conflicts.push((child.to_owned(), parent.to_owned()));
            }
            return;
        }
        let iso = isometry(t);
        if statik {
            e.1.statik = Some(iso);
        } else {
            e.1.push(stamp_ns, iso);
        }
    }

    /// Sort every track; call once all transforms are in.
    pub fn seal(&mut self) {
        for (_, t) in self.edges.values_mut() {
            t.seal();
        }
    }

    /// Does any transform name `frame` (as parent or child)?
    pub fn has_frame(&self, frame: &str) -> bool {
        let frame = frame.trim_start_matches('/');
        self.edges.contains_key(frame) || self.edges.values().any(|(p, _)| p == frame)
    }

    /// Every frame named, sorted (for messages).
    pub fn frames(&self) -> Vec<String> {
        let mut f: Vec<String> = self
            .edges
            .iter()
            .flat_map(|(c, (p, _))| [c.clone(), p.clone()])
            .collect();
        f.sort();
        f.dedup();
        f
    }

    /// The chain from `frame` up to the root: `(frame, parent, transform parent←frame)` at `t`.
    fn up(
        &self,
        frame: &str,
        t: i64,
        stop: Option<&str>,
    ) -> Result<Vec<(String, Isometry3<f64>)>, LookupError> {
        let mut out = Vec::new();
        let mut f = frame.to_owned();
        while Some(f.as_str()) != stop {
            let Some((parent, track)) = self.edges.get(&f) else {
                break;
            };
            out.push((parent.clone(), track.at(t, &f)?));
            f = parent.clone();
            if out.len() > MAX_DEPTH {
                break;
            }
        }
        Ok(out)
    }

    /// The pose of frame `from` in frame `to` at `t` (`to ← from`).
    pub fn lookup(&self, to: &str, from: &str, t: i64) -> Result<Isometry3<f64>, LookupError> {
        let (to, from) = (to.trim_start_matches('/'), from.trim_start_matches('/'));
        if to == from {
            return Ok(Isometry3::identity());
        }
        let no_path = || LookupError::NoPath {
            from: from.to_owned(),
            to: to.to_owned(),
        };
        let chain = self.up(from, t, Some(to))?;
        let compose = |c: &[(String, Isometry3<f64>)]| {
            c.iter()
                .rev()
                .fold(Isometry3::identity(), |acc, (_, x)| acc * x)
        };
        if chain.last().is_some_and(|(p, _)| p == to) {
            // `to` is an ancestor of `from`: the usual case (map → odom → base_link → laser).
            return Ok(compose(&chain));
        }
        // Otherwise through the common ancestor: to←root⁻¹ · root←from.
        let other = self.up(to, t, None)?;
        let root_of = |c: &[(String, Isometry3<f64>)], f: &str| {
            c.last().map_or(f.to_owned(), |(p, _)| p.clone())
        };
        if root_of(&chain, from) != root_of(&other, to) {
            return Err(no_path());
        }
        Ok(compose(&other).inverse() * compose(&chain))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tf(x: f64, y: f64, yaw: f64) -> Transform {
        Transform {
            translation: [x, y, 0.0],
            rotation: [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()],
        }
    }

    #[test]
    fn chains_compose_interpolate_and_refuse_to_extrapolate() {
        let mut t = TfTree::default();
        t.add("map", "odom", 0, &tf(1.0, 0.0, 0.0), true);
        t.add(
            "odom",
            "base_link",
            1_000_000_000,
            &tf(0.0, 0.0, 0.0),
            false,
        );
        t.add(
            "odom",
            "base_link",
            3_000_000_000,
            &tf(2.0, 0.0, 1.0),
            false,
        );
        t.add("base_link", "laser", 0, &tf(0.5, 0.0, 0.0), true);
        t.seal();
        // At a sample: exact.
        let p = pose2(&t.lookup("map", "laser", 3_000_000_000).unwrap());
        assert!((p.x - (3.0 + 0.5 * 1f64.cos())).abs() < 1e-12, "{p:?}");
        assert!((p.theta - 1.0).abs() < 1e-12);
        // Half way: translation and heading half way.
        let p = pose2(&t.lookup("map", "base_link", 2_000_000_000).unwrap());
        assert!(
            (p.x - 2.0).abs() < 1e-12 && (p.theta - 0.5).abs() < 1e-12,
            "{p:?}"
        );
        // Within the edge slack of the first sample: the first sample.
        assert!(t.lookup("map", "laser", 995_000_000).is_ok());
        // Beyond it: extrapolation, naming the frame.
        assert!(matches!(
            t.lookup("map", "laser", 5_000_000_000),
            Err(LookupError::Extrapolation { child, .. }) if child == "base_link"
        ));
        // Inverse direction and across branches.
        let a = t.lookup("laser", "map", 3_000_000_000).unwrap();
        let b = t.lookup("map", "laser", 3_000_000_000).unwrap();
        assert!(((a * b).translation.vector.norm()) < 1e-12);
        assert!(matches!(
            t.lookup("map", "camera", 0),
            Err(LookupError::NoPath { .. })
        ));
        // A second parent for a frame is refused and reported.
        t.add("map", "base_link", 0, &tf(0.0, 0.0, 0.0), false);
        assert_eq!(t.conflicts, vec![("base_link".into(), "map".into())]);
    }

    #[test]
    fn poses_round_trip_through_quaternions_at_samples() {
        let mut tr = Track::default();
        for (k, yaw) in [-3.0, -1.2, 0.0, 0.7, 3.1].into_iter().enumerate() {
            tr.push(k as i64, isometry(&tf(1.5, -2.0, yaw)));
        }
        tr.seal();
        for (k, yaw) in [-3.0, -1.2, 0.0, 0.7, 3.1].into_iter().enumerate() {
            let p = pose2(&tr.at(k as i64, "x").unwrap());
            assert_eq!((p.x, p.y), (1.5, -2.0));
            assert!((p.theta - yaw).abs() < 1e-15, "{yaw}: {}", p.theta);
        }
    }
}

//! Rusinkiewicz half/difference angles (θh, θd, φd) of a direction pair.
//!
//! Conventions (docs/ARCHITECTURE.md): `i` is the incident-side direction and
//! `o` the other one, both pointing away from the surface (normal = +z),
//! `b = normalize(n × h)`, `t = normalize(b × h)`,
//! `φd = atan2(b·i', t·i')` with `i'` the part of `i` orthogonal to `h`.
//!
//! The angles are computed in their well-conditioned forms:
//! `θd = atan2(|i − o|, |i + o|)` and `i' ∝ i − o` (exact identities for unit
//! vectors), so configurations near `θd = 0` or `h = n` keep full precision.
//! In the two degenerate configurations the free choice is exposed as an
//! angle `psi`: `h = n` takes `b` = +y rotated by `psi` about n, and `θd = 0`
//! takes `i' = t·cos psi + b·sin psi`. The BSDF averages over `psi`, which is
//! the mean of the limits from all approach directions.
//!
//! Mirrored step by step in Dr.Jit operations by `cpp_plugin/jit_lookup.h`
//! (held to this code by `python_tests/test_jit_path.py`): change both.

use glam::DVec3;

/// Rusinkiewicz's half/difference angles of a direction pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfDiff {
    /// Angle between the half vector and the normal.
    pub theta_h: f64,
    /// Angle between the half vector and either direction.
    pub theta_d: f64,
    /// Azimuth of the incident direction about the half vector, in [−π, π].
    pub phi_d: f64,
}

/// The half vector's tangent frame `(b, t)` and the unit difference direction
/// `i'`, shared with the Stokes frame construction.
#[derive(Debug, Clone, Copy)]
pub struct Frame {
    /// The half vector.
    pub h: DVec3,
    /// `normalize(n × h)`, or the chosen direction when `h = n`.
    pub b: DVec3,
    /// `b × h`.
    pub t: DVec3,
    /// `normalize(i − o)`, or the chosen direction when `i = o`.
    pub d: DVec3,
    /// Whether `b` or `d` was a free choice (`h = n` or `i = o`).
    pub degenerate: bool,
}

/// Below this squared length a cross product or difference is treated as
/// exactly degenerate; unit inputs in f64 are accurate to ~1e-16. (In the
/// C header for the JIT mirror.)
pub const PBRDF_DEGENERATE_LENGTH2: f64 = 1e-28;

/// The frame of `(i, o)`, with `psi` selecting the choice in degenerate
/// configurations (ignored otherwise).
pub fn frame(i: DVec3, o: DVec3, psi: f64) -> Frame {
    let h = (i + o).normalize();
    let nxh = DVec3::new(-h.y, h.x, 0.0);
    let (sp, cp) = psi.sin_cos();
    let degenerate_h = nxh.length_squared() <= PBRDF_DEGENERATE_LENGTH2;
    let b = if degenerate_h { DVec3::new(-sp, cp, 0.0) } else { nxh.normalize() };
    let t = b.cross(h).normalize();
    let diff = i - o;
    let degenerate_d = diff.length_squared() <= PBRDF_DEGENERATE_LENGTH2;
    let d = if degenerate_d { t * cp + b * sp } else { diff.normalize() };
    Frame { h, b, t, d, degenerate: degenerate_h || degenerate_d }
}

/// The angles of `(i, o)` in the frame `f` (from `frame`).
pub fn angles(i: DVec3, o: DVec3, f: &Frame) -> HalfDiff {
    let theta_h = f.h.truncate().length().atan2(f.h.z);
    let theta_d = (i - o).length().atan2((i + o).length());
    let phi_d = f.b.dot(f.d).atan2(f.t.dot(f.d));
    HalfDiff { theta_h, theta_d, phi_d }
}

/// The angles and the frame of `(i, o)` (ψ = 0 at degenerate frames).
pub fn from_directions(i: DVec3, o: DVec3) -> (HalfDiff, Frame) {
    let f = frame(i, o, 0.0);
    (angles(i, o, &f), f)
}

/// The inverse mapping, with the half vector at azimuth `phi_h`.
pub fn to_directions(a: HalfDiff, phi_h: f64) -> (DVec3, DVec3) {
    let (sh, ch) = a.theta_h.sin_cos();
    let (sd, cd) = a.theta_d.sin_cos();
    let (sp, cp) = a.phi_d.sin_cos();
    let (sa, ca) = phi_h.sin_cos();
    let h = DVec3::new(sh * ca, sh * sa, ch);
    let b = DVec3::new(-sa, ca, 0.0);
    let t = b.cross(h);
    let i = t * (sd * cp) + b * (sd * sp) + h * cd;
    let o = h * (2.0 * i.dot(h)) - i;
    (i, o)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    proptest! {
        #[test]
        fn round_trip(th in 0.001f64..1.5, td in 0.001f64..1.5, pd in -3.1f64..3.1, ph in -3.0f64..3.0) {
            let (i, o) = to_directions(HalfDiff { theta_h: th, theta_d: td, phi_d: pd }, ph);
            let (a, _) = from_directions(i, o);
            prop_assert!((a.theta_h - th).abs() < 1e-9);
            prop_assert!((a.theta_d - td).abs() < 1e-9);
            prop_assert!((a.phi_d - pd).abs() < 1e-9);
        }

        /// The angles do not depend on a rotation of both directions about n.
        #[test]
        fn isotropic_invariance(th in 0.01f64..1.5, td in 0.01f64..1.5, pd in -3.1f64..3.1, ph in -3.0f64..3.0) {
            let (i0, o0) = to_directions(HalfDiff { theta_h: th, theta_d: td, phi_d: pd }, 0.0);
            let (i1, o1) = to_directions(HalfDiff { theta_h: th, theta_d: td, phi_d: pd }, ph);
            let (a, _) = from_directions(i0, o0);
            let (b, _) = from_directions(i1, o1);
            prop_assert!((a.phi_d - b.phi_d).abs() < 1e-9);
        }
    }

    #[test]
    fn reference_formulas_away_from_degeneracies() {
        // θd = acos(h·i), θh = acos(n·h), i' = normalize(i − (i·h)h).
        let i = DVec3::new(0.3, -0.2, 0.9).normalize();
        let o = DVec3::new(-0.5, 0.4, 0.6).normalize();
        let (a, _) = from_directions(i, o);
        let h = (i + o).normalize();
        let b = DVec3::Z.cross(h).normalize();
        let t = b.cross(h).normalize();
        let ip = (i - h * i.dot(h)).normalize();
        assert!((a.theta_d - h.dot(i).acos()).abs() < 1e-12);
        assert!((a.theta_h - h.z.acos()).abs() < 1e-12);
        assert!((a.phi_d - b.dot(ip).atan2(t.dot(ip))).abs() < 1e-12);
    }

    #[test]
    fn degenerate_configurations_are_finite() {
        let n = DVec3::Z;
        let (a, _) = from_directions(n, n);
        assert_eq!((a.theta_h, a.theta_d, a.phi_d), (0.0, 0.0, 0.0));
        let i = DVec3::new(0.6, 0.0, 0.8);
        let o = DVec3::new(-0.6, 0.0, 0.8);
        let (a, _) = from_directions(i, o);
        assert!(a.theta_h.abs() < 1e-15 && (a.theta_d - 0.6f64.asin()).abs() < 1e-12 && a.phi_d.is_finite());
        let (a, _) = from_directions(i, i);
        assert!((a.theta_h - 0.6f64.asin()).abs() < 1e-12 && a.theta_d == 0.0 && a.phi_d == 0.0);
        // Grazing pair.
        let g = DVec3::new(1.0, 0.0, 1e-7).normalize();
        let (a, _) = from_directions(g, DVec3::new(-1.0, 0.0, 1e-7).normalize());
        assert!(a.theta_d <= FRAC_PI_2 && a.theta_h < 1e-6 && a.phi_d.abs() <= PI);
    }
}

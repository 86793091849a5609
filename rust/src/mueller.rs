//! Mueller matrices and changes of Stokes reference frames, matching the
//! conventions of Mitsuba 3 (`include/mitsuba/render/mueller.h`).
//!
//! Mirrored step by step in Dr.Jit operations by `cpp_plugin/jit_lookup.h`
//! (held to this code by `python_tests/test_jit_path.py`): change both.

use glam::DVec3;

/// Row-major 4×4 Mueller matrix, entry (row i, column j) at `[i][j]`.
pub type Mueller = [[f64; 4]; 4];

/// Mitsuba's implicit Stokes basis vector of a propagation direction: the
/// first tangent of Duff et al.'s orthonormal basis ("Building an
/// Orthonormal Basis, Revisited", JCGT 2017), as `coordinate_system(w).first`.
pub fn stokes_basis(w: DVec3) -> DVec3 {
    let sign = 1f64.copysign(w.z);
    let a = -1.0 / (sign + w.z);
    let b = w.x * w.y * a;
    DVec3::new(1.0 + sign * w.x * w.x * a, sign * b, -sign * w.x)
}

/// The rotation of a Stokes vector's frame, as `(cos 2θ, sin 2θ)`, taking the
/// basis `current` to `target` about `forward` (θ positive counter-clockwise
/// when looking against `forward`, Mitsuba's `rotate_stokes_basis`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rotator {
    /// cos 2θ of the rotation angle θ.
    pub c2: f64,
    /// sin 2θ of the rotation angle θ.
    pub s2: f64,
}

impl Rotator {
    /// The rotator taking the Stokes basis `current` to `target` about `forward`.
    pub fn between(forward: DVec3, current: DVec3, target: DVec3) -> Rotator {
        let c = current.dot(target);
        let s = forward.dot(current.cross(target));
        let r2 = c * c + s * s;
        if r2 == 0.0 || !r2.is_finite() {
            return Rotator { c2: 1.0, s2: 0.0 };
        }
        Rotator { c2: (c * c - s * s) / r2, s2: 2.0 * c * s / r2 }
    }

    /// The rotator as a matrix: rows (1,0,0,0), (0,c,s,0), (0,−s,c,0), (0,0,0,1).
    pub fn matrix(self) -> Mueller {
        let Rotator { c2: c, s2: s } = self;
        [[1.0, 0.0, 0.0, 0.0], [0.0, c, s, 0.0], [0.0, -s, c, 0.0], [0.0, 0.0, 0.0, 1.0]]
    }
}

/// `R_out · M · R_inᵀ` (Mitsuba's `rotate_mueller_basis`), using the sparsity
/// of the rotators: only rows and columns 1 and 2 change.
#[inline]
pub fn rotate_basis<T>(m: &mut [T; 16], r_in: Rotator, r_out: Rotator)
where
    T: Copy + Into<f64> + FromF64,
{
    let (ci, si, co, so) = (r_in.c2, r_in.s2, r_out.c2, r_out.s2);
    // Columns: M · R_inᵀ mixes columns 1 and 2.
    for row in 0..4 {
        let a: f64 = m[row * 4 + 1].into();
        let b: f64 = m[row * 4 + 2].into();
        m[row * 4 + 1] = T::from_f64(a * ci + b * si);
        m[row * 4 + 2] = T::from_f64(-a * si + b * ci);
    }
    // Rows: R_out · (…) mixes rows 1 and 2.
    for col in 0..4 {
        let a: f64 = m[4 + col].into();
        let b: f64 = m[8 + col].into();
        m[4 + col] = T::from_f64(co * a + so * b);
        m[8 + col] = T::from_f64(-so * a + co * b);
    }
}

/// Conversion from f64 (Mueller matrices in f32 or f64).
pub trait FromF64 {
    /// The value of `v` in this type.
    fn from_f64(v: f64) -> Self;
}
impl FromF64 for f32 {
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
}
impl FromF64 for f64 {
    fn from_f64(v: f64) -> f64 {
        v
    }
}

/// The product `a · b`.
pub fn mul(a: &Mueller, b: &Mueller) -> Mueller {
    let mut r = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            r[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    r
}

/// The transpose of `a`.
pub fn transpose(a: &Mueller) -> Mueller {
    let mut r = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            r[i][j] = a[j][i];
        }
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn unit(x: f64, y: f64, z: f64) -> DVec3 {
        DVec3::new(x, y, z).normalize()
    }

    proptest! {
        #[test]
        fn stokes_basis_is_orthonormal(x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0) {
            let w = DVec3::new(x, y, z);
            prop_assume!(w.length() > 1e-3);
            let w = w.normalize();
            let s = stokes_basis(w);
            prop_assert!((s.length() - 1.0).abs() < 1e-9);
            prop_assert!(s.dot(w).abs() < 1e-9);
        }

        /// Rotators are orthogonal, compose by angle addition, and undo each other.
        #[test]
        fn rotators_are_orthogonal(a in -7.0f64..7.0, b in -7.0f64..7.0) {
            let fwd = DVec3::Z;
            let x = |t: f64| DVec3::new(t.cos(), t.sin(), 0.0);
            let r = Rotator::between(fwd, x(0.0), x(a));
            let m = r.matrix();
            let p = mul(&m, &transpose(&m));
            for i in 0..4 { for j in 0..4 {
                let id = (i == j) as u8 as f64;
                prop_assert!((p[i][j] - id).abs() < 1e-12);
            }}
            let rab = mul(&Rotator::between(fwd, x(a), x(a + b)).matrix(), &m);
            let direct = Rotator::between(fwd, x(0.0), x(a + b)).matrix();
            for i in 0..4 { for j in 0..4 { prop_assert!((rab[i][j] - direct[i][j]).abs() < 1e-9); }}
        }

        #[test]
        fn sparse_rotation_equals_matrix_product(vals in proptest::collection::vec(-1.0f64..1.0, 16), a in -3.0f64..3.0, b in -3.0f64..3.0) {
            let mut m = [0.0f64; 16];
            m.copy_from_slice(&vals);
            let x = |t: f64| DVec3::new(t.cos(), t.sin(), 0.0);
            let (ri, ro) = (Rotator::between(DVec3::Z, x(0.0), x(a)), Rotator::between(DVec3::Z, x(0.0), x(b)));
            let mm: Mueller = std::array::from_fn(|i| std::array::from_fn(|j| m[i * 4 + j]));
            let expect = mul(&mul(&ro.matrix(), &mm), &transpose(&ri.matrix()));
            rotate_basis(&mut m, ri, ro);
            for i in 0..4 { for j in 0..4 { prop_assert!((m[i*4+j] - expect[i][j]).abs() < 1e-12); }}
        }
    }

    #[test]
    fn horizontal_light_reads_as_diagonal_in_a_45_degree_basis() {
        // mueller.h's own example: [1,1,0,0] in basis x reads [1,0,1,0] in basis (x−y)/√2.
        let r = Rotator::between(DVec3::Z, DVec3::X, unit(1.0, -1.0, 0.0));
        let m = r.matrix();
        let s = [1.0, 1.0, 0.0, 0.0];
        let out: Vec<f64> = (0..4).map(|i| (0..4).map(|k| m[i][k] * s[k]).sum()).collect();
        assert!((out[1]).abs() < 1e-12 && (out[2] - 1.0).abs() < 1e-12, "{out:?}");
    }
}

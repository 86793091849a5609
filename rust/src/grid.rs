//! Sorted 1-D grids with O(1) cell lookup where the spacing allows it.
//!
//! `locate` reproduces the reference's cell choice exactly: the cell index is
//! the largest `i` in `[0, n-2]` with `x_i < x`, and the weight of the upper
//! node is clamped to `[0, 1]` (constant extrapolation outside the grid).
//!
//! Mirrored step by step in Dr.Jit operations by `cpp_plugin/jit_lookup.h`
//! (held to this code by `python_tests/test_jit_path.py`): change both.

use std::f64::consts::{FRAC_PI_2, PI};

/// How an axis's nodes are spaced, which decides how a cell is found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Spacing {
    /// `x_i = x_0 + i·dx`.
    Uniform,
    /// Matusik's θh mapping, `x_i = (i/(n-1))²·x_{n-1}`.
    Square,
    /// Anything else: binary search.
    Irregular,
}

/// A grid axis: strictly increasing finite node values.
#[derive(Debug, Clone)]
pub struct Axis {
    values: Vec<f64>,
    spacing: Spacing,
    /// Scale that maps `x` (or √x for `Square`) to a fractional index.
    inv_step: f64,
}

/// A cell of an axis: lower node index and the weight of the upper node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    /// Index of the cell's lower node.
    pub index: usize,
    /// Weight of the upper node, in [0, 1].
    pub t: f64,
}

/// The four axes of a pBRDF table, in storage order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TableAxis {
    /// φd, the difference azimuth (radians).
    PhiD,
    /// θd, the difference angle (radians).
    ThetaD,
    /// θh, the half-vector angle (radians).
    ThetaH,
    /// The band centres (nm).
    Wavelength,
}

impl TableAxis {
    /// The axes in storage order.
    pub const ALL: [TableAxis; 4] = [TableAxis::PhiD, TableAxis::ThetaD, TableAxis::ThetaH, TableAxis::Wavelength];

    /// The TensorFile field holding this axis's nodes.
    pub fn field(self) -> &'static str {
        match self {
            TableAxis::PhiD => "phi_d",
            TableAxis::ThetaD => "theta_d",
            TableAxis::ThetaH => "theta_h",
            TableAxis::Wavelength => "wvls",
        }
    }

    /// The KAIST dataset's grid of `n` nodes, used when a file has no grid
    /// field: φd uniform on [−π, π], θd uniform on [0, π/2], θh =
    /// (i/(n−1))²·π/2 (Matusik's mapping), bands 450–650 nm. Angles are
    /// rounded to f32 as if they had been stored in the file, so a grid this
    /// large can be invalid (nodes rounding to equal values): an error.
    pub fn implicit(self, n: usize) -> Result<Axis, String> {
        let denom = (n.max(2) - 1) as f64;
        let f = |i: usize| -> f64 {
            let u = i as f64 / denom;
            match self {
                TableAxis::PhiD => (-PI + 2.0 * PI * u) as f32 as f64,
                TableAxis::ThetaD => (FRAC_PI_2 * u) as f32 as f64,
                TableAxis::ThetaH => (FRAC_PI_2 * u * u) as f32 as f64,
                TableAxis::Wavelength if n == 5 => [450.0, 500.0, 550.0, 600.0, 650.0][i],
                TableAxis::Wavelength => 450.0 + 200.0 * u,
            }
        };
        Axis::new((0..n).map(f).collect()).map_err(|e| format!("the implicit {} grid of {n} nodes is invalid: {e}", self.field()))
    }

    /// How `implicit` lays out the nodes (for the user's log).
    pub fn implicit_description(self) -> &'static str {
        match self {
            TableAxis::PhiD => "φd uniform on [-π, π]",
            TableAxis::ThetaD => "θd uniform on [0, π/2]",
            TableAxis::ThetaH => "θh = (i/(N-1))²·π/2",
            TableAxis::Wavelength => "bands 450–650 nm",
        }
    }
}

impl Axis {
    /// Builds an axis from its node values; the spacing is detected from them.
    pub fn new(values: Vec<f64>) -> Result<Axis, String> {
        if values.is_empty() {
            return Err("grid has no points".into());
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("grid value {i} is not finite ({})", values[i]));
        }
        if let Some(i) = values.windows(2).position(|w| !(w[1] > w[0])) {
            return Err(format!("grid is not strictly increasing (value {} = {} is followed by {})", i, values[i], values[i + 1]));
        }
        let n = values.len();
        let (first, last) = (values[0], values[n - 1]);
        let span = last - first;
        let tol = 1e-5 * span.abs().max(1e-30);
        let mut spacing = Spacing::Irregular;
        let mut inv_step = 0.0;
        if n >= 2 {
            let step = span / (n - 1) as f64;
            if values.iter().enumerate().all(|(i, &v)| (v - (first + i as f64 * step)).abs() <= tol) {
                spacing = Spacing::Uniform;
                inv_step = 1.0 / step;
            } else if first == 0.0
                && values.iter().enumerate().all(|(i, &v)| {
                    let u = i as f64 / (n - 1) as f64;
                    (v - u * u * last).abs() <= tol
                })
            {
                spacing = Spacing::Square;
                inv_step = (n - 1) as f64 / last.sqrt();
            }
        }
        let mut axis = Axis { values, spacing, inv_step };
        if !axis.guess_is_within_one_cell() {
            axis.spacing = Spacing::Irregular;
        }
        Ok(axis)
    }

    /// The O(1) guess of the cell of `x` (Uniform and Square), clamped to [0, n − 2].
    #[inline]
    fn guess(&self, x: f64) -> usize {
        let last = (self.values.len().max(2) - 2) as f64;
        match self.spacing {
            Spacing::Uniform => ((x - self.values[0]) * self.inv_step).floor(),
            Spacing::Square => (x.max(0.0).sqrt() * self.inv_step).floor(),
            Spacing::Irregular => 0.0,
        }
        .clamp(0.0, last) as usize
    }

    /// Whether the O(1) guess is at most one cell off everywhere, so that one
    /// step each way settles it (as `locate` and the JIT mirror do). The
    /// guess is monotone in x, so it suffices that for every cell i, whose
    /// points are (values[i], values[i + 1]], guess(values[i]) ≥ i − 1 and
    /// guess(values[i + 1]) ≤ i + 1.
    fn guess_is_within_one_cell(&self) -> bool {
        if self.spacing == Spacing::Irregular {
            return true;
        }
        let v = &self.values;
        (0..v.len().saturating_sub(1)).all(|i| self.guess(v[i]) + 1 >= i && self.guess(v[i + 1]) <= i + 1)
    }

    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.values.len()
    }
    /// Whether the axis has no nodes (never, for a valid axis).
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }
    /// The node values, strictly increasing.
    pub fn values(&self) -> &[f64] {
        &self.values
    }
    /// How the nodes are spaced.
    pub fn spacing(&self) -> Spacing {
        self.spacing
    }
    /// Scale from `x` (Uniform: `x − x₀`; Square: `√x`) to a fractional index.
    pub fn inv_step(&self) -> f64 {
        self.inv_step
    }

    /// The cell holding `x`: the largest `i` ≤ n − 2 with `values[i] < x`, and the clamped weight of node `i + 1`.
    #[inline]
    pub fn locate(&self, x: f64) -> Cell {
        let v = &self.values;
        let n = v.len();
        if n == 1 {
            return Cell { index: 0, t: 0.0 };
        }
        let last = n - 2;
        // NaN lands on the first node; callers reject NaN queries earlier.
        let x = if x.is_nan() { v[0] } else { x };
        let mut i = match self.spacing {
            Spacing::Irregular => v.partition_point(|&g| g < x).clamp(1, last + 1) - 1,
            _ => self.guess(x),
        };
        // The guess is at most one off (checked at construction): one step
        // each way settles it on the exact rule, as in the JIT mirror.
        if i > 0 && !(v[i] < x) {
            i -= 1;
        }
        if i < last && v[i + 1] < x {
            i += 1;
        }
        let t = ((x - v[i]) / (v[i + 1] - v[i])).clamp(0.0, 1.0);
        Cell { index: i, t }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The reference rule, by linear scan.
    fn reference(v: &[f64], x: f64) -> Cell {
        let mut i = 0;
        for k in 0..v.len() - 1 {
            if v[k] < x {
                i = k;
            }
        }
        Cell { index: i, t: ((x - v[i]) / (v[i + 1] - v[i])).clamp(0.0, 1.0) }
    }

    fn implicit(a: TableAxis, n: usize) -> Axis {
        a.implicit(n).unwrap()
    }

    #[test]
    fn implicit_grids_too_fine_for_f32_are_an_error() {
        // Neighbouring θd nodes round to the same f32 near π/2 for n ≳ 2·10⁷.
        let e = TableAxis::ThetaD.implicit(20_000_000).unwrap_err();
        assert!(e.contains("theta_d") && e.contains("not strictly increasing"), "{e}");
        assert_eq!(implicit(TableAxis::Wavelength, 5).values(), &[450.0, 500.0, 550.0, 600.0, 650.0]);
    }

    #[test]
    fn detects_spacing() {
        assert_eq!(implicit(TableAxis::PhiD, 361).spacing(), Spacing::Uniform);
        assert_eq!(implicit(TableAxis::ThetaD, 91).spacing(), Spacing::Uniform);
        assert_eq!(implicit(TableAxis::ThetaH, 91).spacing(), Spacing::Square);
        assert_eq!(Axis::new(vec![0.0, 1.0, 5.0]).unwrap().spacing(), Spacing::Irregular);
    }

    #[test]
    fn rejects_bad_grids() {
        assert!(Axis::new(vec![0.0, 2.0, 1.0]).unwrap_err().contains("not strictly increasing"));
        assert!(Axis::new(vec![0.0, 1.0, 1.0]).is_err());
        assert!(Axis::new(vec![0.0, f64::NAN]).unwrap_err().contains("not finite"));
        assert!(Axis::new(vec![]).is_err());
    }

    #[test]
    fn at_nodes_and_between() {
        let a = implicit(TableAxis::ThetaH, 9);
        for (k, &x) in a.values().iter().enumerate() {
            let c = a.locate(x);
            // A node is reached from the cell below it, with weight 1.
            if k == 0 {
                assert_eq!(c, Cell { index: 0, t: 0.0 });
            } else {
                assert_eq!(c.index, k - 1);
                assert_eq!(c.t, 1.0);
            }
        }
        let c = a.locate(0.5 * (a.values()[3] + a.values()[4]));
        assert_eq!(c.index, 3);
        assert!((c.t - 0.5).abs() < 1e-12);
        assert_eq!(a.locate(-1.0), Cell { index: 0, t: 0.0 });
        assert_eq!(a.locate(10.0), Cell { index: 7, t: 1.0 });
    }

    proptest! {
        /// Grids detected as uniform or square-spaced (here: perturbed within
        /// the detection tolerance, up to 600 nodes) are located exactly with
        /// one settling step; where the guess could be two off, the axis
        /// falls back to binary search.
        #[test]
        fn one_step_settles_every_detected_grid(n in 2usize..600, square in any::<bool>(), seed in 0u64..1000, x in -0.1f64..1.7) {
            let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let mut jitter = || {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 1.9e-5 * 1.5
            };
            let v: Vec<f64> = (0..n).map(|i| {
                let u = i as f64 / (n - 1) as f64;
                let base = if square { u * u * 1.5 } else { u * 1.5 };
                if i == 0 && square { 0.0 } else { base + jitter() }
            }).collect();
            if let Ok(a) = Axis::new(v) {
                let c = a.locate(x);
                let r = reference(a.values(), x);
                prop_assert_eq!(c.index, r.index);
                if a.spacing() != Spacing::Irregular {
                    prop_assert!(a.guess_is_within_one_cell());
                }
            }
        }

        #[test]
        fn matches_linear_scan(x in -4.0f64..4.0, which in 0usize..4) {
            let a = match which {
                0 => implicit(TableAxis::PhiD, 22),
                1 => implicit(TableAxis::ThetaD, 9),
                2 => implicit(TableAxis::ThetaH, 91),
                _ => Axis::new(vec![-1.0, -0.5, 0.1, 0.2, 3.0]).unwrap(),
            };
            let c = a.locate(x);
            let r = reference(a.values(), x);
            prop_assert_eq!(c.index, r.index);
            prop_assert!((c.t - r.t).abs() < 1e-12);
        }
    }
}

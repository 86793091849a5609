//! Filling missing bins of a table (paper §5, "Hole filling"): the smoothest
//! interpolant, i.e. the solution of Laplace's equation in the holes with the
//! measured bins as boundary values, by Gauss–Seidel iterations over the
//! angular dimensions (φd, θd, θh) only; each band and each Mueller entry is
//! its own problem (never mixed).
//!
//! The Laplacian is taken in grid-index space (the table's own
//! parameterization: the θh grid is already dense where lobes are sharp);
//! φd wraps around when the grid covers the full circle (its first and last
//! nodes are the same angle); at the θd and θh ends the missing neighbour is
//! left out (zero normal derivative).

use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};

/// Where a running band's fill reports its progress, for a caller watching
/// from another thread: sweeps done, and the largest update of the last
/// sweep (relative, as `FillReport::last_update`) as `f64` bits.
pub struct Progress<'a> {
    /// Sweeps done so far.
    pub sweeps: &'a AtomicU64,
    /// `f64::to_bits` of the last sweep's largest relative update.
    pub update: &'a AtomicU64,
}

/// What a fill did, over all bands.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FillReport {
    /// Missing bins (any entry NaN), counted per band.
    pub missing: usize,
    /// Missing bins that were filled.
    pub filled: usize,
    /// Missing bins with no measured bin connected to them (left NaN).
    pub unreachable: usize,
    /// Gauss–Seidel sweeps of the slowest band.
    pub iterations: usize,
    /// Whether every band converged within the sweep limit.
    pub converged: bool,
    /// Largest update of the last sweep, relative to the band's largest |M00|.
    pub last_update: f64,
    /// Largest residual |x − mean of neighbours| at the end, relative to the
    /// band's largest |M00|.
    pub residual: f64,
}

/// Table geometry: node counts (φd, θd, θh, bands) and entries per node,
/// values laid out φd-major with the entries innermost.
#[derive(Debug, Clone, Copy)]
pub struct Shape {
    /// Node counts of φd, θd, θh and bands.
    pub nodes: [usize; 4],
    /// Matrix entries per node (16, or 1).
    pub entries: usize,
    /// Whether φd wraps around (the grid spans the full circle, both ends included).
    pub periodic_phi: bool,
}

impl Shape {
    fn cells(&self) -> usize {
        self.nodes[0] * self.nodes[1] * self.nodes[2]
    }

    /// The angular neighbours of a cell.
    fn neighbours(&self, cell: usize) -> impl Iterator<Item = usize> + '_ {
        let [np, nd, nh, _] = self.nodes;
        let (p, d, h) = (cell / (nd * nh), cell / nh % nd, cell % nh);
        let at = move |p: usize, d: usize, h: usize| (p * nd + d) * nh + h;
        let wrap = self.periodic_phi && np > 2;
        let pm = if p > 0 {
            Some(p - 1)
        } else if wrap {
            Some(np - 2)
        } else {
            None
        };
        let pp = if p + 1 < np {
            Some(p + 1)
        } else if wrap {
            Some(1)
        } else {
            None
        };
        [
            pm.map(|q| at(q, d, h)),
            pp.map(|q| at(q, d, h)),
            (d > 0).then(|| at(p, d - 1, h)),
            (d + 1 < nd).then(|| at(p, d + 1, h)),
            (h > 0).then(|| at(p, d, h - 1)),
            (h + 1 < nh).then(|| at(p, d, h + 1)),
        ]
        .into_iter()
        .flatten()
    }
}

/// A neighbour of a hole: another hole (its index among the holes) or a
/// measured node (its value offset).
#[derive(Clone, Copy)]
enum Neighbour {
    Hole(usize),
    Known(usize),
}

struct Band {
    filled: Vec<(usize, Vec<f64>)>,
    missing: usize,
    unreachable: usize,
    iterations: usize,
    converged: bool,
    last_update: f64,
    residual: f64,
}

/// Fills the NaN bins of `values` in place, sweeping until the largest
/// update falls below `tol` (relative to the band's largest |M00|) or
/// `max_sweeps` is reached. Bands run in parallel; `progress` is empty or
/// holds one slot per band, updated after every sweep.
pub fn fill(values: &mut [f32], shape: Shape, tol: f64, max_sweeps: usize, progress: &[Progress]) -> FillReport {
    let bands: Vec<Band> =
        (0..shape.nodes[3]).into_par_iter().map(|b| fill_band(values, shape, b, tol, max_sweeps, progress.get(b))).collect();
    let mut r = FillReport { converged: true, ..Default::default() };
    let e = shape.entries;
    for band in bands {
        for (offset, x) in &band.filled {
            for k in 0..e {
                values[offset + k] = x[k] as f32;
            }
        }
        r.missing += band.missing;
        r.filled += band.filled.len();
        r.unreachable += band.unreachable;
        r.iterations = r.iterations.max(band.iterations);
        r.converged &= band.converged;
        r.last_update = r.last_update.max(band.last_update);
        r.residual = r.residual.max(band.residual);
    }
    r
}

fn fill_band(values: &[f32], shape: Shape, band: usize, tol: f64, max_sweeps: usize, progress: Option<&Progress>) -> Band {
    let (e, nb) = (shape.entries, shape.nodes[3]);
    let offset = |cell: usize| (cell * nb + band) * e;
    let missing_at = |cell: usize| values[offset(cell)..offset(cell) + e].iter().any(|x| x.is_nan());
    let cells = shape.cells();
    let mut hole_index = vec![usize::MAX; cells];
    let mut holes = Vec::new();
    for c in 0..cells {
        if missing_at(c) {
            hole_index[c] = holes.len();
            holes.push(c);
        }
    }
    // Holes connected to a measured bin (breadth-first from the measured rim).
    let mut reachable = vec![false; holes.len()];
    let mut queue: std::collections::VecDeque<usize> =
        (0..holes.len()).filter(|&j| shape.neighbours(holes[j]).any(|n| hole_index[n] == usize::MAX)).collect();
    for &j in &queue {
        reachable[j] = true;
    }
    while let Some(j) = queue.pop_front() {
        for n in shape.neighbours(holes[j]) {
            let k = hole_index[n];
            if k != usize::MAX && !reachable[k] {
                reachable[k] = true;
                queue.push_back(k);
            }
        }
    }
    let active: Vec<usize> = (0..holes.len()).filter(|&j| reachable[j]).collect();
    let neighbours: Vec<Vec<Neighbour>> = active
        .iter()
        .map(|&j| {
            shape
                .neighbours(holes[j])
                .filter_map(|n| match hole_index[n] {
                    usize::MAX => Some(Neighbour::Known(offset(n))),
                    k if reachable[k] => Some(Neighbour::Hole(k)),
                    _ => None,
                })
                .collect()
        })
        .collect();
    let scale = (0..cells)
        .filter(|&c| hole_index[c] == usize::MAX)
        .map(|c| values[offset(c)].abs() as f64)
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    // Unknowns, all entries of a hole together (each entry its own problem).
    let mut x = vec![0.0f64; holes.len() * e];
    let mean = |x: &[f64], nb: &[Neighbour], k: usize| {
        let s: f64 = nb
            .iter()
            .map(|n| match *n {
                Neighbour::Hole(h) => x[h * e + k],
                Neighbour::Known(o) => values[o + k] as f64,
            })
            .sum();
        s / nb.len() as f64
    };
    let (mut sweeps, mut last_update, mut converged) = (0, 0.0, active.is_empty());
    while !converged && sweeps < max_sweeps {
        sweeps += 1;
        last_update = 0.0f64;
        for (a, &j) in active.iter().enumerate() {
            for k in 0..e {
                let v = mean(&x, &neighbours[a], k);
                last_update = last_update.max((v - x[j * e + k]).abs());
                x[j * e + k] = v;
            }
        }
        last_update /= scale;
        converged = last_update <= tol;
        if let Some(p) = progress {
            p.update.store(last_update.to_bits(), Ordering::Relaxed);
            p.sweeps.store(sweeps as u64, Ordering::Relaxed);
        }
    }
    let residual = active
        .iter()
        .enumerate()
        .flat_map(|(a, &j)| (0..e).map(move |k| (a, j, k)))
        .map(|(a, j, k)| (x[j * e + k] - mean(&x, &neighbours[a], k)).abs())
        .fold(0.0, f64::max)
        / scale;
    Band {
        filled: active.iter().map(|&j| (offset(holes[j]), x[j * e..(j + 1) * e].to_vec())).collect(),
        missing: holes.len(),
        unreachable: holes.len() - active.len(),
        iterations: sweeps,
        converged,
        last_update,
        residual,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shape(nodes: [usize; 4], entries: usize) -> Shape {
        Shape { nodes, entries, periodic_phi: true }
    }

    #[test]
    fn a_harmonic_function_is_recovered_exactly() {
        // Linear in the θd and θh indices (harmonic, and smooth across the
        // φd wrap since it does not depend on φd): the fill must reproduce it.
        let s = shape([9, 8, 10, 2], 2);
        let f = |d: usize, h: usize, b: usize, k: usize| 1.0 + 0.1 * d as f64 + 0.05 * h as f64 + b as f64 - 0.3 * k as f64;
        let mut v = vec![0f32; 9 * 8 * 10 * 2 * 2];
        let truth = {
            for p in 0..9 {
                for d in 0..8 {
                    for h in 0..10 {
                        for b in 0..2 {
                            for k in 0..2 {
                                v[((((p * 8 + d) * 10 + h) * 2 + b) * 2) + k] = f(d, h, b, k) as f32;
                            }
                        }
                    }
                }
            }
            v.clone()
        };
        // A hole: θd ≤ 2 (touching the θd = 0 end) for some θh, all φd.
        for p in 0..9 {
            for d in 1..3 {
                for h in 2..6 {
                    for k in 0..4 {
                        v[(((p * 8 + d) * 10 + h) * 2) * 2 + k] = f32::NAN;
                    }
                }
            }
        }
        let r = fill(&mut v, s, 1e-9, 10_000, &[]);
        assert_eq!((r.missing, r.filled, r.unreachable), (9 * 2 * 4 * 2, 9 * 2 * 4 * 2, 0), "{r:?}");
        assert!(r.converged && r.residual < 1e-6, "{r:?}");
        let err = v.iter().zip(&truth).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(err < 1e-5, "{err}");
    }

    #[test]
    fn progress_reports_each_bands_sweeps_and_last_update() {
        let s = shape([9, 8, 10, 2], 1);
        let mut v: Vec<f32> = (0..9 * 8 * 10 * 2).map(|i| (i % 7) as f32).collect();
        for i in (0..v.len()).filter(|i| i % 3 == 0) {
            v[i] = f32::NAN;
        }
        let slots: Vec<(AtomicU64, AtomicU64)> = (0..2).map(|_| (AtomicU64::new(0), AtomicU64::new(0))).collect();
        let watch: Vec<Progress> = slots.iter().map(|(a, b)| Progress { sweeps: a, update: b }).collect();
        let r = fill(&mut v, s, 1e-6, 10_000, &watch);
        let sweeps: Vec<u64> = slots.iter().map(|(a, _)| a.load(Ordering::Relaxed)).collect();
        let update = slots.iter().map(|(_, b)| f64::from_bits(b.load(Ordering::Relaxed))).fold(0.0, f64::max);
        assert!(r.converged && sweeps.iter().all(|&n| n > 1), "{r:?} {sweeps:?}");
        assert_eq!(*sweeps.iter().max().unwrap() as usize, r.iterations);
        assert_eq!(update, r.last_update);
    }

    #[test]
    fn holes_without_measured_neighbours_stay_missing() {
        let s = shape([3, 3, 3, 1], 1);
        let mut v = vec![f32::NAN; 27];
        let r = fill(&mut v, s, 1e-9, 100, &[]);
        assert_eq!((r.missing, r.filled, r.unreachable), (27, 0, 27));
        assert!(v.iter().all(|x| x.is_nan()));
        // Nothing missing: nothing to do.
        let mut w = vec![1.0f32; 27];
        assert_eq!(fill(&mut w, s, 1e-9, 100, &[]).missing, 0);
    }

    #[test]
    fn phi_d_wraps_around_the_circle() {
        let s = shape([5, 1, 1, 1], 1);
        // Nodes 0 and 4 are the same angle; node 0 is missing: its
        // neighbours are nodes 1 and 3 (not 4, its own duplicate).
        let mut v = vec![f32::NAN, 2.0, 7.0, 4.0, 9.0];
        fill(&mut v, s, 1e-12, 100, &[]);
        assert!((v[0] - 3.0).abs() < 1e-6, "{v:?}");
        let mut w = vec![f32::NAN, 2.0, 7.0, 4.0, 9.0];
        fill(&mut w, Shape { periodic_phi: false, ..s }, 1e-12, 100, &[]);
        assert!((w[0] - 2.0).abs() < 1e-6, "{w:?}");
    }
}

//! Filling missing bins of a table (paper §5, "Hole filling"): the smoothest
//! interpolant, i.e. the solution of Laplace's equation in the holes with the
//! measured bins as boundary values, over the angular dimensions (φd, θd,
//! θh) only; each band and each Mueller entry is its own problem (never
//! mixed). Solved by BiCGSTAB with an aggregation multigrid preconditioner:
//! a fixed number of iterations whatever the holes' size (plain
//! Gauss–Seidel needs sweeps growing with the square of the hole's width).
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
    /// Iterations done so far.
    pub sweeps: &'a AtomicU64,
    /// `f64::to_bits` of the last iteration's largest distance of a hole from
    /// its neighbours' mean (relative, as `FillReport::last_update`).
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
    /// Solver iterations of the slowest band.
    pub iterations: usize,
    /// Whether every band converged within the sweep limit.
    pub converged: bool,
    /// Largest distance of a hole from its neighbours' mean at the last
    /// iteration, relative to the band's largest |M00|.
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

/// Fills the NaN bins of `values` in place: the discrete Laplace equation
/// over the holes (each hole the mean of its neighbours), solved by
/// BiCGSTAB preconditioned with an aggregation multigrid V-cycle until
/// every hole is within `tol` (relative to the band's largest |M00|) of
/// its neighbours' mean, or `max_sweeps` iterations. Bands run in
/// parallel; `progress` is empty or holds one slot per band, updated after
/// every iteration.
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
    let mut unknown = vec![u32::MAX; holes.len()];
    for (a, &j) in active.iter().enumerate() {
        unknown[j] = a as u32;
    }
    let neighbours: Vec<Vec<Neighbour>> = active
        .iter()
        .map(|&j| {
            shape
                .neighbours(holes[j])
                .filter_map(|n| match hole_index[n] {
                    usize::MAX => Some(Neighbour::Known(offset(n))),
                    k if reachable[k] => Some(Neighbour::Hole(unknown[k] as usize)),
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
    // The system A·x = b: deg·x_i − Σ hole neighbours = Σ measured neighbours.
    let n = active.len();
    let mut fine = Csr::with_rows(n);
    let mut b = vec![0.0f64; n * e];
    for (i, nbs) in neighbours.iter().enumerate() {
        fine.diag[i] = nbs.len() as f64;
        for nb in nbs {
            match *nb {
                Neighbour::Hole(j) => {
                    fine.col.push(j as u32);
                    fine.val.push(-1.0);
                }
                Neighbour::Known(o) => {
                    for k in 0..e {
                        b[i * e + k] += values[o + k] as f64;
                    }
                }
            }
        }
        fine.ptr[i + 1] = fine.col.len();
    }
    let coords: Vec<[u32; 3]> = active
        .iter()
        .map(|&j| {
            let c = holes[j];
            let [_, nd, nh, _] = shape.nodes;
            [(c / (nd * nh)) as u32, (c / nh % nd) as u32, (c % nh) as u32]
        })
        .collect();
    let mut x = vec![0.0f64; n * e];
    let (mut iterations, mut converged, mut last_update, mut residual) = (0, true, 0.0, 0.0);
    if n > 0 {
        let mg = Multigrid::new(fine, coords, e);
        (iterations, converged, last_update) = bicgstab(&mg, &b, &mut x, tol * scale, max_sweeps, progress, scale);
        // Each hole's distance from its neighbours' mean, the measure of convergence.
        let mut r = vec![0.0; n * e];
        residual_of(&mg.levels[0], &b, &x, &mut r, e);
        residual = r.iter().enumerate().map(|(q, v)| v.abs() / mg.levels[0].diag[q / e]).fold(0.0, f64::max) / scale;
    }
    Band {
        filled: active.iter().enumerate().map(|(a, &j)| (offset(holes[j]), x[a * e..(a + 1) * e].to_vec())).collect(),
        missing: holes.len(),
        unreachable: holes.len() - active.len(),
        iterations,
        converged,
        last_update,
        residual,
    }
}

/// A sparse matrix: its diagonal, and its off-diagonal entries by rows.
struct Csr {
    diag: Vec<f64>,
    ptr: Vec<usize>,
    col: Vec<u32>,
    val: Vec<f64>,
}

impl Csr {
    fn with_rows(n: usize) -> Csr {
        Csr { diag: vec![0.0; n], ptr: vec![0; n + 1], col: Vec::with_capacity(6 * n), val: Vec::with_capacity(6 * n) }
    }

    fn rows(&self) -> usize {
        self.diag.len()
    }

    /// y = A·x for `e` interleaved vectors.
    fn apply(&self, x: &[f64], y: &mut [f64], e: usize) {
        y.par_chunks_mut(e).enumerate().for_each(|(i, yi)| {
            for k in 0..e {
                yi[k] = self.diag[i] * x[i * e + k];
            }
            for t in self.ptr[i]..self.ptr[i + 1] {
                let j = self.col[t] as usize;
                for k in 0..e {
                    yi[k] += self.val[t] * x[j * e + k];
                }
            }
        });
    }

    /// One Gauss–Seidel sweep on A·x = b, forward or backward.
    fn gauss_seidel(&self, b: &[f64], x: &mut [f64], e: usize, forward: bool) {
        let n = self.rows();
        let mut s = vec![0.0f64; e];
        for step in 0..n {
            let i = if forward { step } else { n - 1 - step };
            s.copy_from_slice(&b[i * e..(i + 1) * e]);
            for t in self.ptr[i]..self.ptr[i + 1] {
                let j = self.col[t] as usize;
                for k in 0..e {
                    s[k] -= self.val[t] * x[j * e + k];
                }
            }
            for k in 0..e {
                x[i * e + k] = s[k] / self.diag[i];
            }
        }
    }
}

fn residual_of(a: &Csr, b: &[f64], x: &[f64], r: &mut [f64], e: usize) {
    a.apply(x, r, e);
    for (ri, bi) in r.iter_mut().zip(b) {
        *ri = bi - *ri;
    }
}

/// Aggregation multigrid: each level's unknowns grouped 2 × 2 × 2 by their
/// grid position (φd, θd, θh), the coarse operator Pᵀ·A·P of the
/// piecewise-constant prolongation P, down to a dense LU solve.
struct Multigrid {
    levels: Vec<Csr>,
    /// Per level but the last, each unknown's aggregate on the next level.
    parent: Vec<Vec<u32>>,
    coarsest: DenseLu,
    e: usize,
}

/// Below this many unknowns a level is solved directly.
const DIRECT: usize = 600;

impl Multigrid {
    fn new(fine: Csr, mut coords: Vec<[u32; 3]>, e: usize) -> Multigrid {
        let mut levels = vec![fine];
        let mut parent = Vec::new();
        while levels.last().map_or(0, Csr::rows) > DIRECT && levels.len() < 24 {
            let a = levels.last().unwrap();
            let mut index = std::collections::HashMap::new();
            let mut up = Vec::with_capacity(a.rows());
            let mut next = Vec::new();
            for c in &coords {
                let key = [c[0] / 2, c[1] / 2, c[2] / 2];
                let id = *index.entry(key).or_insert_with(|| {
                    next.push(key);
                    next.len() as u32 - 1
                });
                up.push(id);
            }
            if next.len() == a.rows() {
                break; // nothing left to group
            }
            levels.push(galerkin(a, &up, next.len()));
            parent.push(up);
            coords = next;
        }
        let coarsest = DenseLu::new(levels.last().unwrap());
        Multigrid { levels, parent, coarsest, e }
    }

    /// z ≈ A⁻¹·r: one V-cycle from zero (Gauss–Seidel forward before the
    /// coarse correction, backward after).
    fn precondition(&self, r: &[f64], z: &mut [f64]) {
        z.iter_mut().for_each(|v| *v = 0.0);
        self.cycle(0, r, z);
    }

    fn cycle(&self, l: usize, b: &[f64], x: &mut [f64]) {
        let e = self.e;
        if l + 1 == self.levels.len() {
            self.coarsest.solve(b, x, e);
            return;
        }
        let a = &self.levels[l];
        a.gauss_seidel(b, x, e, true);
        let mut r = vec![0.0; b.len()];
        residual_of(a, b, x, &mut r, e);
        let nc = self.levels[l + 1].rows();
        let mut rc = vec![0.0; nc * e];
        for (i, &p) in self.parent[l].iter().enumerate() {
            for k in 0..e {
                rc[p as usize * e + k] += r[i * e + k];
            }
        }
        let mut xc = vec![0.0; nc * e];
        self.cycle(l + 1, &rc, &mut xc);
        for (i, &p) in self.parent[l].iter().enumerate() {
            for k in 0..e {
                x[i * e + k] += xc[p as usize * e + k];
            }
        }
        a.gauss_seidel(b, x, e, false);
    }
}

/// Pᵀ·A·P for the piecewise-constant prolongation of `up` (fine → aggregate).
fn galerkin(a: &Csr, up: &[u32], nc: usize) -> Csr {
    let mut diag = vec![0.0; nc];
    let mut entries: Vec<(u32, u32, f64)> = Vec::with_capacity(a.col.len());
    for i in 0..a.rows() {
        let pi = up[i];
        diag[pi as usize] += a.diag[i];
        for t in a.ptr[i]..a.ptr[i + 1] {
            let pj = up[a.col[t] as usize];
            if pj == pi {
                diag[pi as usize] += a.val[t];
            } else {
                entries.push((pi, pj, a.val[t]));
            }
        }
    }
    entries.par_sort_unstable_by_key(|&(i, j, _)| ((i as u64) << 32) | j as u64);
    let mut c = Csr::with_rows(nc);
    c.diag = diag;
    let mut row = 0usize;
    for (i, j, v) in entries {
        while row < i as usize {
            row += 1;
            c.ptr[row] = c.col.len();
        }
        if c.col.len() > c.ptr[row] && *c.col.last().unwrap() == j {
            *c.val.last_mut().unwrap() += v;
        } else {
            c.col.push(j);
            c.val.push(v);
        }
    }
    while row < nc {
        row += 1;
        c.ptr[row] = c.col.len();
    }
    c
}

/// A small matrix's LU factors (partial pivoting), for the coarsest level.
struct DenseLu {
    n: usize,
    lu: Vec<f64>,
    pivot: Vec<usize>,
}

impl DenseLu {
    fn new(a: &Csr) -> DenseLu {
        let n = a.rows();
        let mut lu = vec![0.0; n * n];
        for i in 0..n {
            lu[i * n + i] = a.diag[i];
            for t in a.ptr[i]..a.ptr[i + 1] {
                lu[i * n + a.col[t] as usize] += a.val[t];
            }
        }
        let mut pivot = vec![0; n];
        for c in 0..n {
            let p = (c..n).max_by(|&x, &y| lu[x * n + c].abs().total_cmp(&lu[y * n + c].abs())).unwrap();
            pivot[c] = p;
            if p != c {
                for k in 0..n {
                    lu.swap(c * n + k, p * n + k);
                }
            }
            let d = lu[c * n + c];
            if d == 0.0 {
                continue; // singular (a floating component): left as is, the Krylov method copes
            }
            for r in c + 1..n {
                let f = lu[r * n + c] / d;
                lu[r * n + c] = f;
                if f != 0.0 {
                    for k in c + 1..n {
                        lu[r * n + k] -= f * lu[c * n + k];
                    }
                }
            }
        }
        DenseLu { n, lu, pivot }
    }

    fn solve(&self, b: &[f64], x: &mut [f64], e: usize) {
        let n = self.n;
        x.copy_from_slice(b);
        for c in 0..n {
            let p = self.pivot[c];
            if p != c {
                for k in 0..e {
                    x.swap(c * e + k, p * e + k);
                }
            }
        }
        for r in 0..n {
            for c in 0..r {
                let f = self.lu[r * n + c];
                if f != 0.0 {
                    for k in 0..e {
                        x[r * e + k] -= f * x[c * e + k];
                    }
                }
            }
        }
        for r in (0..n).rev() {
            for c in r + 1..n {
                let f = self.lu[r * n + c];
                if f != 0.0 {
                    for k in 0..e {
                        x[r * e + k] -= f * x[c * e + k];
                    }
                }
            }
            let d = self.lu[r * n + r];
            for k in 0..e {
                x[r * e + k] = if d != 0.0 { x[r * e + k] / d } else { 0.0 };
            }
        }
    }
}

/// Right-preconditioned BiCGSTAB on the `e` interleaved systems A·x = b at
/// once (each with its own scalars; one that has converged is left alone),
/// until every row's residual over its diagonal is at most `tol` (absolute)
/// or `max_iterations`. Returns the iterations, whether all converged, and
/// the largest residual over diagonal at the end relative to `scale`.
fn bicgstab(
    mg: &Multigrid,
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max_iterations: usize,
    progress: Option<&Progress>,
    scale: f64,
) -> (usize, bool, f64) {
    let a = &mg.levels[0];
    let (n, e) = (a.rows(), mg.e);
    let worst = |r: &[f64], k: usize| (0..n).map(|i| r[i * e + k].abs() / a.diag[i]).fold(0.0, f64::max);
    let dot = |u: &[f64], v: &[f64], k: usize| (0..n).map(|i| u[i * e + k] * v[i * e + k]).sum::<f64>();
    let mut r = vec![0.0; n * e];
    residual_of(a, b, x, &mut r, e);
    let r0 = r.clone();
    let (mut p, mut v) = (vec![0.0; n * e], vec![0.0; n * e]);
    let (mut y, mut z, mut s, mut t) = (vec![0.0; n * e], vec![0.0; n * e], vec![0.0; n * e], vec![0.0; n * e]);
    let mut rho = vec![1.0; e];
    let mut alpha = vec![1.0; e];
    let mut omega = vec![1.0; e];
    let mut done: Vec<bool> = (0..e).map(|k| worst(&r, k) <= tol).collect();
    let mut it = 0;
    let mut last = (0..e).map(|k| worst(&r, k)).fold(0.0, f64::max);
    while !done.iter().all(|&d| d) && it < max_iterations {
        it += 1;
        for k in (0..e).filter(|&k| !done[k]) {
            let rho_new = dot(&r0, &r, k);
            let beta = (rho_new / rho[k]) * (alpha[k] / omega[k]);
            rho[k] = rho_new;
            for i in 0..n {
                let q = i * e + k;
                p[q] = r[q] + beta * (p[q] - omega[k] * v[q]);
            }
        }
        mg.precondition(&p, &mut y);
        a.apply(&y, &mut v, e);
        for k in (0..e).filter(|&k| !done[k]) {
            let d = dot(&r0, &v, k);
            alpha[k] = if d != 0.0 { rho[k] / d } else { 0.0 };
            for i in 0..n {
                let q = i * e + k;
                s[q] = r[q] - alpha[k] * v[q];
            }
        }
        mg.precondition(&s, &mut z);
        a.apply(&z, &mut t, e);
        for k in (0..e).filter(|&k| !done[k]) {
            let tt = dot(&t, &t, k);
            omega[k] = if tt != 0.0 { dot(&t, &s, k) / tt } else { 0.0 };
            for i in 0..n {
                let q = i * e + k;
                x[q] += alpha[k] * y[q] + omega[k] * z[q];
                r[q] = s[q] - omega[k] * t[q];
            }
            if omega[k] == 0.0 || rho[k] == 0.0 {
                residual_of(a, b, x, &mut t, e); // a breakdown: restart from the true residual
                for i in 0..n {
                    r[i * e + k] = t[i * e + k];
                }
                rho[k] = 1.0;
                alpha[k] = 1.0;
                omega[k] = 1.0;
                for i in 0..n {
                    p[i * e + k] = 0.0;
                    v[i * e + k] = 0.0;
                }
            }
        }
        for k in 0..e {
            done[k] = done[k] || worst(&r, k) <= tol;
        }
        last = (0..e).map(|k| worst(&r, k)).fold(0.0, f64::max);
        if let Some(pr) = progress {
            pr.update.store((last / scale).to_bits(), Ordering::Relaxed);
            pr.sweeps.store(it as u64, Ordering::Relaxed);
        }
    }
    // The recurrence's residual drifts from the true one: judge by the true one.
    residual_of(a, b, x, &mut r, e);
    let true_worst = (0..e).map(|k| worst(&r, k)).fold(0.0, f64::max);
    last = last.max(true_worst);
    (it, true_worst <= tol * 1.0001 || true_worst / scale <= 1e-12, last / scale)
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
        assert!(r.converged && sweeps.iter().all(|&n| n >= 1), "{r:?} {sweeps:?}");
        assert_eq!(*sweeps.iter().max().unwrap() as usize, r.iterations);
        assert_eq!(update, r.last_update);
    }

    #[test]
    fn a_large_hole_converges_in_a_few_iterations() {
        // θd below a fifth of its range missing everywhere (the retro-reflection
        // hole, grown), and every third φd slab missing above θd's middle: the
        // Gauss–Seidel sweeps this would need grow with the square of the
        // holes' width (thousands), the multigrid's iterations do not.
        let (np, nd, nh) = (91, 46, 46);
        let s = shape([np, nd, nh, 1], 16);
        let mut v = vec![0f32; np * nd * nh * 16];
        for p in 0..np {
            for d in 0..nd {
                for h in 0..nh {
                    for k in 0..16 {
                        let q = ((p * nd + d) * nh + h) * 16 + k;
                        let t = (p as f32 * 0.07).sin() + 0.02 * d as f32 + ((h * 7 + k) % 5) as f32 * 0.1;
                        v[q] = if d < nd / 5 || (p % 3 == 0 && d > nd / 2) { f32::NAN } else { t };
                    }
                }
            }
        }
        let r = fill(&mut v, s, 1e-7, 200, &[]);
        assert!(r.converged && r.iterations <= 40 && r.residual <= 1e-7, "{r:?}");
        assert!(v.iter().all(|x| x.is_finite()));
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

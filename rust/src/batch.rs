//! Structure-of-arrays queries, evaluated in parallel (rayon). Outputs are
//! component-major: value `k` of query `i` is at `out[k * n + i]`, which is
//! the layout the JIT variants load as one array per component.

use crate::bsdf::{Mode, Pbrdf};

/// Input arrays of a batch, each of length `n` (optional ones may be absent).
pub struct Inputs<'a> {
    /// Number of queries.
    pub n: usize,
    /// Incident directions (x, y, z components).
    pub wi: [&'a [f32]; 3],
    /// Outgoing directions (eval, pdf).
    pub wo: Option<[&'a [f32]; 3]>,
    /// Four wavelengths per query (spectral without a fixed wavelength).
    pub wavelengths: Option<[&'a [f32]; 4]>,
    /// The lobe-choice random numbers (sample).
    pub sample1: Option<&'a [f32]>,
    /// The direction random numbers (sample).
    pub sample2: Option<[&'a [f32]; 2]>,
    /// 0 marks an inactive query (zero output); absent: all active.
    pub active: Option<&'a [u8]>,
}

/// Queries per parallel task: large enough to amortise scheduling, small
/// enough to balance two to sixteen cores.
const CHUNK: usize = 2048;

/// A raw output pointer shared by tasks that write disjoint indices.
#[derive(Clone, Copy)]
struct Out(*mut f32);
// SAFETY: every task writes only the indices of its own chunk.
unsafe impl Send for Out {}
unsafe impl Sync for Out {}

impl Out {
    /// SAFETY: `k * n + i` must be in bounds and owned by the calling task.
    #[inline]
    unsafe fn put(self, n: usize, k: usize, i: usize, v: f32) {
        *self.0.add(k * n + i) = v;
    }
}

impl Inputs<'_> {
    fn wl(&self, i: usize) -> [f32; 4] {
        self.wavelengths.map_or([0.0; 4], |w| [w[0][i], w[1][i], w[2][i], w[3][i]])
    }
    fn active(&self, i: usize) -> bool {
        self.active.is_none_or(|a| a[i] != 0)
    }
    fn dir(v: &[&[f32]; 3], i: usize) -> [f32; 3] {
        [v[0][i], v[1][i], v[2][i]]
    }
}

fn for_chunks(n: usize, f: impl Fn(std::ops::Range<usize>) + Sync) {
    use rayon::prelude::*;
    (0..n.div_ceil(CHUNK)).into_par_iter().for_each(|c| f(c * CHUNK..((c + 1) * CHUNK).min(n)));
}

/// `out` has `b.values_per_query() * n` elements.
pub fn eval(b: &Pbrdf, inp: &Inputs, mode: Mode, out: &mut [f32]) {
    let (n, vpq) = (inp.n, b.values_per_query());
    assert!(out.len() >= vpq * n);
    let wo = inp.wo.expect("eval needs wo");
    let o = Out(out.as_mut_ptr());
    for_chunks(n, |r| {
        let mut v = [0f32; 64];
        for i in r {
            let v = &mut v[..vpq];
            if inp.active(i) {
                b.eval(Inputs::dir(&inp.wi, i), Inputs::dir(&wo, i), &inp.wl(i), mode, v);
            } else {
                v.fill(0.0);
            }
            for (k, &x) in v.iter().enumerate() {
                // SAFETY: i < n is in this task's chunk, k < vpq.
                unsafe { o.put(n, k, i, x) };
            }
        }
    });
}

/// `out` has `n` elements.
pub fn pdf(b: &Pbrdf, inp: &Inputs, out: &mut [f32]) {
    let wo = inp.wo.expect("pdf needs wo");
    let o = Out(out[..inp.n].as_mut_ptr());
    for_chunks(inp.n, |r| {
        for i in r {
            let p = if inp.active(i) { b.pdf(Inputs::dir(&inp.wi, i), Inputs::dir(&wo, i)) } else { 0.0 };
            // SAFETY: i < n is in this task's chunk.
            unsafe { o.put(0, 0, i, p) };
        }
    });
}

/// `wo_out` has `3n`, `pdf_out` `n` and `weight_out` `values_per_query() * n` elements.
pub fn sample(b: &Pbrdf, inp: &Inputs, mode: Mode, wo_out: &mut [f32], pdf_out: &mut [f32], weight_out: &mut [f32]) {
    let (n, vpq) = (inp.n, b.values_per_query());
    assert!(wo_out.len() >= 3 * n && pdf_out.len() >= n && weight_out.len() >= vpq * n);
    let (s1, s2) = (inp.sample1.expect("sample needs sample1"), inp.sample2.expect("sample needs sample2"));
    let (ow, op, ov) = (Out(wo_out.as_mut_ptr()), Out(pdf_out.as_mut_ptr()), Out(weight_out.as_mut_ptr()));
    for_chunks(n, |r| {
        let mut v = [0f32; 64];
        for i in r {
            let v = &mut v[..vpq];
            let (wo, p) = if inp.active(i) {
                b.sample(Inputs::dir(&inp.wi, i), s1[i], [s2[0][i], s2[1][i]], &inp.wl(i), mode, v)
            } else {
                v.fill(0.0);
                ([0.0; 3], 0.0)
            };
            // SAFETY: i < n is in this task's chunk; k is within each output's component count.
            unsafe {
                for (k, &x) in wo.iter().enumerate() {
                    ow.put(n, k, i, x);
                }
                op.put(0, 0, i, p);
                for (k, &x) in v.iter().enumerate() {
                    ov.put(n, k, i, x);
                }
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bsdf::{Color, Options, Sampling};
    use crate::storage::Precision;
    use crate::table::Table;
    use std::sync::Arc;

    #[test]
    fn batch_equals_single_queries() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/data/spectralon_lowres.pbsdf");
        for sampling in [Sampling::Proxy, Sampling::Tabulated] {
            let options = Options {
                alpha_sample: Some(0.2),
                sampling,
                wavelength: None,
                polarized: true,
                color: Color::Spectral,
                precision: Precision::Single,
            };
            batch_equals_single_queries_with(Pbrdf::new(Arc::new(Table::open(&p).unwrap()), options).unwrap());
        }
    }

    fn batch_equals_single_queries_with(b: Pbrdf) {
        let n = 5000;
        let r = |k: usize, i: usize| (((i * 7919 + k * 104729) % 10007) as f32 / 10007.0) * 2.0 - 1.0;
        let cols: Vec<Vec<f32>> = (0..6).map(|k| (0..n).map(|i| r(k, i) + if k % 3 == 2 { 1.0 } else { 0.0 }).collect()).collect();
        let wl: Vec<Vec<f32>> = (0..4).map(|k| (0..n).map(|i| 400.0 + 300.0 * (r(k + 6, i) + 1.0) / 2.0).collect()).collect();
        let u: Vec<Vec<f32>> = (0..3).map(|k| (0..n).map(|i| (r(k + 10, i) + 1.0) / 2.0).collect()).collect();
        let active: Vec<u8> = (0..n).map(|i| (i % 5 != 0) as u8).collect();
        let inp = Inputs {
            n,
            wi: [&cols[0], &cols[1], &cols[2]],
            wo: Some([&cols[3], &cols[4], &cols[5]]),
            wavelengths: Some([&wl[0], &wl[1], &wl[2], &wl[3]]),
            sample1: Some(&u[0]),
            sample2: Some([&u[1], &u[2]]),
            active: Some(&active),
        };
        let mut out = vec![0.0; 64 * n];
        eval(&b, &inp, Mode::Importance, &mut out);
        let (mut wo, mut pd, mut w) = (vec![0.0; 3 * n], vec![0.0; n], vec![0.0; 64 * n]);
        sample(&b, &inp, Mode::Radiance, &mut wo, &mut pd, &mut w);
        for i in 0..n {
            let mut v = [0.0f32; 64];
            if active[i] != 0 {
                b.eval(Inputs::dir(&inp.wi, i), Inputs::dir(&inp.wo.unwrap(), i), &inp.wl(i), Mode::Importance, &mut v);
            }
            for k in 0..64 {
                assert_eq!(out[k * n + i], v[k]);
            }
            if active[i] != 0 {
                let (d, p) = b.sample(Inputs::dir(&inp.wi, i), u[0][i], [u[1][i], u[2][i]], &inp.wl(i), Mode::Radiance, &mut v);
                assert_eq!((wo[i], wo[n + i], wo[2 * n + i], pd[i]), (d[0], d[1], d[2], p));
                assert_eq!(w[63 * n + i], v[63]);
            } else {
                assert_eq!(pd[i], 0.0);
            }
        }
    }
}

//! Measured polarimetric BRDFs (Baek et al. 2020, "Image-Based Acquisition
//! and Modeling of Polarimetric Reflectance"): loading KAIST pBRDF tables,
//! Rusinkiewicz lookup with Stokes frame rotations onto Mitsuba 3's bases,
//! and the Lambert+GGX importance-sampling proxy, behind a C ABI.
//! `docs/ARCHITECTURE.md` describes the layers and conventions.

#![warn(missing_docs)]
// `!(x > 0.0)` is deliberate throughout: NaN takes the rejecting branch.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Index loops mirror the formulas (and the JIT mirror's code) they implement.
#![allow(clippy::needless_range_loop)]

pub mod batch;
pub mod bsdf;
mod cie_tables;
pub mod error;
pub mod ffi;
pub mod fill;
pub mod grid;
mod linalg;
pub mod mueller;
pub mod polarimetry;
mod row_cache;
pub mod rusinkiewicz;
pub mod sampling;
pub mod shared;
pub mod spectral;
pub mod storage;
pub mod table;
pub mod tabulated;
pub mod tensor_file;
pub mod validity;

//! Spectral handling: bands are interpolated linearly in
//! wavelength and clamped outside the measured range. For RGB and
//! monochrome renders the interpolated spectrum of each matrix entry is
//! integrated against the CIE 1931 colour matching functions under D65 and
//! mapped to linear sRGB (or luminance Y). Because interpolation is linear
//! in the band values, that integral is a fixed weighted sum of the bands,
//! computed once per table here.

use crate::cie_tables::{CIE_FIRST_NM, CIE_STEP_NM, CIE_XYZ_D65};
use crate::grid::Axis;

/// XYZ → linear sRGB (IEC 61966-2-1, D65 white).
pub(crate) const XYZ_TO_SRGB: [[f64; 3]; 3] =
    [[3.2404542, -1.5371385, -0.4985314], [-0.9692660, 1.8760108, 0.0415560], [0.0556434, -0.2040259, 1.0572252]];

/// Per band, the weights that turn band values into (X, Y, Z): the
/// integral of that band's interpolation hat function times D65 times the
/// colour matching functions, normalised so that a flat spectrum of 1 has
/// Y = 1.
pub fn band_xyz_weights(bands: &Axis) -> Vec<[f64; 3]> {
    let mut w = vec![[0.0; 3]; bands.len()];
    let mut norm = 0.0;
    for (k, row) in CIE_XYZ_D65.iter().enumerate() {
        let lambda = CIE_FIRST_NM + CIE_STEP_NM * k as f64;
        let [x, y, z, d65] = *row;
        norm += y * d65;
        let c = bands.locate(lambda);
        for (band, hat) in [(c.index, 1.0 - c.t), (c.index + 1, c.t)] {
            if hat != 0.0 && band < bands.len() {
                for (acc, cmf) in w[band].iter_mut().zip([x, y, z]) {
                    *acc += hat * cmf * d65;
                }
            }
        }
    }
    for b in &mut w {
        for v in b.iter_mut() {
            *v /= norm;
        }
    }
    w
}

/// Per band, the weights that turn band values into linear sRGB.
pub fn band_srgb_weights(bands: &Axis) -> Vec<[f64; 3]> {
    band_xyz_weights(bands).into_iter().map(|xyz| std::array::from_fn(|c| (0..3).map(|k| XYZ_TO_SRGB[c][k] * xyz[k]).sum())).collect()
}

/// Per band, the weight of luminance Y.
pub fn band_luminance_weights(bands: &Axis) -> Vec<f64> {
    band_xyz_weights(bands).into_iter().map(|xyz| xyz[1]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kaist_bands() -> Axis {
        Axis::new(vec![450.0, 500.0, 550.0, 600.0, 650.0]).unwrap()
    }

    #[test]
    fn flat_spectrum_is_white() {
        let rgb = band_srgb_weights(&kaist_bands());
        for c in 0..3 {
            let s: f64 = rgb.iter().map(|w| w[c]).sum();
            assert!((s - 1.0).abs() < 2e-3, "channel {c}: {s}");
        }
        let y: f64 = band_luminance_weights(&kaist_bands()).iter().sum();
        assert!((y - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_red_band_is_red() {
        let rgb = band_srgb_weights(&kaist_bands());
        let red = rgb[4];
        assert!(red[0] > red[1] && red[0] > red[2], "{red:?}");
        let blue = rgb[0];
        assert!(blue[2] > blue[0] && blue[2] > blue[1], "{blue:?}");
    }
}

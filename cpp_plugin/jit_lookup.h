// The symbolic path of the `pbrdf` plugin's JIT variants: the Rust core's
// eval / pdf / sample (rust/src/bsdf.rs, sampling.rs, tabulated.rs, table.rs,
// rusinkiewicz.rs, mueller.rs) written in Dr.Jit operations, so that it
// fuses into Mitsuba's kernels. Dr.Jit code cannot call host code inside a
// kernel, so this is the one place the math exists twice: it mirrors the
// core step by step — angles, frames and sampling in float64, weights and
// interpolation in float32 — and python_tests/test_jit_path.py holds the two
// to 1e-6. The table, its grids and every parameter are kernel inputs
// (evaluated or opaque arrays), never literals, so changing them does not
// recompile; only the table's shape and axis kinds are compiled in. The
// core's thresholds and axis kinds come through pbrdf.h (PBRDF_DEGENERATE_LENGTH2,
// PBRDF_GGX_D_MIN, PBRDF_VNDF_*, PbrdfSpacing), never retyped here.

#pragma once

#include <mitsuba/core/vector.h>
#include <mitsuba/render/mueller.h>
#include <drjit/while_loop.h>

#include <pbrdf.h>

#include <limits>
#include <vector>

NAMESPACE_BEGIN(mitsuba)

template <typename Float, typename Spectrum> class PbrdfJit {
public:
    MI_IMPORT_CORE_TYPES()
    using UnpolarizedSpectrum = unpolarized_spectrum_t<Spectrum>;
    using Wavelength = wavelength_t<Spectrum>;
    using Mask64 = dr::mask_t<Float64>;
    using Half = dr::float16_array_t<Float>;
    static constexpr size_t Channels = dr::size_v<UnpolarizedSpectrum>;
    static constexpr bool Polarized = is_polarized_v<Spectrum>;
    /// One channel's matrix, row-major (only entry 0 when unpolarized).
    using Matrix16 = dr::Array<Float, 16>;
    using Mats = dr::Array<Matrix16, Channels>;

    PbrdfJit(const PbrdfTableView &v, float alpha, float cosine_weight, float wavelength) {
        for (size_t k = 0; k < 4; ++k) {
            const PbrdfAxis &a = v.axes[k];
            m_axes[k] = { dr::load<Float64>(a.values, a.len), (uint32_t) a.len, a.spacing,
                          dr::opaque<Float64>(a.values[0]), dr::opaque<Float64>(a.inv_step) };
        }
        m_entries = (uint32_t) v.entries;
        for (size_t k = 0; k < 4; ++k)
            m_strides[k] = dr::opaque<UInt32>((uint32_t) v.strides[k]);
        if (v.precision == PBRDF_PRECISION_HALF)
            m_half = dr::load<Half>((const dr::half *) v.data, v.len);
        else
            m_single = dr::load<Float>((const float *) v.data, v.len);
        if (v.band_weights)
            m_band_weights = dr::load<Float64>(v.band_weights, 3 * v.axes[3].len);
        // RGB and mono without a fixed wavelength: a view without band
        // weights holds the bands integrated into the channels (pbrdf.h).
        m_integrated = !is_spectral_v<Spectrum> && !v.band_weights && !(wavelength > 0.f);
        m_degenerate_samples = (uint32_t) v.degenerate_samples;
        m_wavelength = wavelength > 0.f ? dr::opaque<Float64>(wavelength) : Float64(-1.0);
        m_fixed_wavelength = wavelength > 0.f;
        set_sampling(alpha, cosine_weight);
    }

    /// Samples with the core's tabulated distributions (copied) instead of the proxy.
    void set_tabulated(const PbrdfTabulatedView &v) {
        m_tab.ni = (uint32_t) v.n_theta_i;
        m_tab.nh = (uint32_t) v.n_theta_h;
        m_tab.nphi = (uint32_t) v.n_phi;
        m_tab.vers_edges = dr::load<Float64>(v.vers_edges, v.n_theta_h + 1);
        m_tab.marginal = dr::load<Float>(v.marginal, v.n_theta_i * (v.n_theta_h + 1));
        m_tab.conditional = dr::load<Float>(v.conditional, v.n_theta_i * v.n_theta_h * (v.n_phi + 1));
        m_tab.density = dr::load<Float>(v.density, v.n_theta_i * v.n_theta_h * v.n_phi);
        m_tab.cosine_weight = dr::opaque<Float>(v.cosine_weight);
        m_tab.margin = v.margin;
        m_tabulated = true;
    }

    void set_sampling(float alpha, float cosine_weight) {
        m_alpha = dr::opaque<Float64>((double) alpha);
        m_cosine_weight = dr::opaque<Float>(cosine_weight);
    }

    /// BSDF·cosθo: per channel the matrix on Mitsuba's Stokes bases (entry 0
    /// only when unpolarized). `radiance` selects the transport mode.
    Mats eval(const Vector3f &wi_, const Vector3f &wo_, const Wavelength &wl, bool radiance,
              Mask active) const {
        auto [wi, ok_i] = unit(wi_);
        auto [wo, ok_o] = unit(wo_);
        Mask valid = active && Mask(ok_i && ok_o && wi.z() > 0.0 && wo.z() > 0.0);
        return eval_unit(wi, wo, wl, radiance, valid);
    }

    Float pdf(const Vector3f &wi_, const Vector3f &wo_, Mask active) const {
        auto [wi, ok_i] = unit(wi_);
        auto [wo, ok_o] = unit(wo_);
        return dr::select(active && Mask(ok_i && ok_o), Float(sampling_pdf(wi, wo)), 0.f);
    }

    struct Sample { Vector3f wo; Float pdf; Mats weight; };

    Sample sample(const Vector3f &wi_, const Float &s1, const Point2f &s2, const Wavelength &wl,
                  bool radiance, Mask active) const {
        auto [wi, ok] = unit(wi_);
        Mask go = active && Mask(ok && wi.z() > 0.0) && dr::isfinite(s1) && dr::isfinite(s2.x()) &&
                  dr::isfinite(s2.y());
        Float64 u0 = Float64(s2.x()), u1 = Float64(s2.y());
        Vector3d cosine = square_to_cosine_hemisphere(u0, u1);
        Vector3d wo;
        Float64 pdf64;
        if (m_tabulated) {
            // A tabulated sample's pdf is its cell's; a cosine sample's the full mixture's.
            auto [t_wo, t_pdf] = tab_sample(wi, s1, s2, go);
            Mask64 cosine_lane = Mask64(s1 < m_tab.cosine_weight);
            wo = dr::select(cosine_lane, cosine, t_wo);
            pdf64 = dr::select(cosine_lane, tab_pdf(wi, wo), t_pdf);
        } else {
            Vector3d m = sample_visible(wi, u0, u1);
            wo = dr::select(Mask64(s1 < m_cosine_weight), cosine, m * (2.0 * dot3(wi, m)) - wi);
            pdf64 = proxy_pdf(wi, wo);
        }
        go &= Mask(dr::all(dr::isfinite(wo)));
        Mask positive = go && Mask(pdf64 > 0.0);
        Sample s;
        s.wo = dr::select(go, Vector3f(wo), 0.f);
        s.pdf = dr::select(positive, Float(pdf64), 0.f);
        s.weight = eval_unit(wi, wo, wl, radiance, positive);
        Float inv = Float(1.0 / pdf64);
        for (size_t c = 0; c < Channels; ++c)
            s.weight[c] = dr::select(positive, s.weight[c] * inv, 0.f);
        return s;
    }

private:
    struct Axis {
        Float64 values;
        uint32_t n = 1, spacing = 0;
        Float64 x0, inv_step;

        /// The largest i ≤ n − 2 with values[i] < x, and the clamped weight of
        /// node i + 1 (grid.rs `locate`).
        std::pair<UInt32, Float> locate(Float64 x) const {
            if (n == 1)
                return { UInt32(0), Float(0.f) };
            uint32_t last = n - 2;
            x = dr::select(dr::isnan(x), x0, x);
            UInt32 i;
            if (spacing == PBRDF_SPACING_IRREGULAR) {
                UInt32 base(0);
                for (uint32_t len = n; len > 1; len -= len / 2) {
                    UInt32 mid = base + len / 2;
                    base = dr::select(dr::gather<Float64>(values, mid) < x, mid, base);
                }
                UInt32 count = base + dr::select(dr::gather<Float64>(values, base) < x, 1u, 0u);
                i = dr::select(count > 0u, count - 1u, 0u);
                i = dr::minimum(i, last);
            } else {
                Float64 g = spacing == PBRDF_SPACING_UNIFORM ? (x - x0) * inv_step
                                                             : dr::sqrt(dr::maximum(x, 0.0)) * inv_step;
                i = UInt32(dr::clip(dr::floor(g), 0.0, (double) last));
            }
            // One step each way: the core reports O(1) spacings only where
            // the guess is at most one cell off (grid.rs).
            i = dr::select(i > 0u && !(dr::gather<Float64>(values, i) < x), i - 1u, i);
            i = dr::select(i < last && dr::gather<Float64>(values, i + 1u) < x, i + 1u, i);
            Float64 lo = dr::gather<Float64>(values, i), hi = dr::gather<Float64>(values, i + 1u);
            return { i, Float(dr::clip((x - lo) / (hi - lo), 0.0, 1.0)) };
        }
    };

    /// A direction made unit length in float64 (bsdf.rs `unit`); false for
    /// NaN, ±Inf and zero input, which become the normal: every later index
    /// (a table cell, a sampling bin) is then in range even where the lane's
    /// result is masked, since a gather at a NaN-derived index could read
    /// anywhere.
    static std::pair<Vector3d, Mask64> unit(const Vector3f &v) {
        // Subnormal components count as zero, as in the core.
        Vector3d w(dr::select(dr::abs(v) < std::numeric_limits<float>::min(), 0.f, v));
        Float64 l2 = dot3(w, w);
        Mask64 ok = dr::isfinite(l2) && l2 > 0.0;
        Float64 len = dr::sqrt(dr::select(ok, l2, 1.0));
        // Component-wise division, as the core (not a multiplication by 1/len).
        Vector3d u(w.x() / len, w.y() / len, w.z() / len);
        return { dr::select(ok, u, Vector3d(0.0, 0.0, 1.0)), ok };
    }

    struct Frame { Vector3d h, b, t, d; Mask64 degenerate; };

    /// rusinkiewicz.rs `frame`, with (sin ψ, cos ψ) choosing degenerate frames.
    static Frame frame(const Vector3d &i, const Vector3d &o, const Float64 &sp, const Float64 &cp) {
        const double eps2 = PBRDF_DEGENERATE_LENGTH2;
        Vector3d h = normalize_exact(i + o);
        Vector3d nxh(-h.y(), h.x(), 0.0);
        Mask64 deg_h = dot3(nxh, nxh) <= eps2;
        Vector3d b = dr::select(deg_h, Vector3d(-sp, cp, 0.0), normalize_exact(nxh));
        Vector3d t = normalize_exact(cross3(b, h));
        Vector3d diff = i - o;
        Mask64 deg_d = dot3(diff, diff) <= eps2;
        Vector3d d = dr::select(deg_d, t * cp + b * sp, normalize_exact(diff));
        return { h, b, t, d, deg_h || deg_d };
    }

    // glam's vector operations, with the same roundings (no fused
    // multiply-adds): sign decisions at the seams (e.g. φd = ±π) then agree.
    static Float64 dot3(const Vector3d &a, const Vector3d &b) {
        return a.x() * b.x() + a.y() * b.y() + a.z() * b.z();
    }
    static Vector3d cross3(const Vector3d &a, const Vector3d &b) {
        return Vector3d(a.y() * b.z() - b.y() * a.z(), a.z() * b.x() - b.z() * a.x(), a.x() * b.y() - b.x() * a.y());
    }
    static Float64 norm3(const Vector3d &v) { return dr::sqrt(dot3(v, v)); }
    static Vector3d normalize_exact(const Vector3d &v) { return v * (1.0 / norm3(v)); }

    /// The 8 corners' element offsets and weights of the (φd, θd, θh) cell.
    struct Corners { UInt32 offset[8]; Float weight[8]; };

    Corners corners(const Float64 &phi_d, const Float64 &theta_d, const Float64 &theta_h) const {
        Float64 x[3] = { phi_d, theta_d, theta_h };
        UInt32 idx[3];
        Float t[3];
        for (size_t k = 0; k < 3; ++k)
            std::tie(idx[k], t[k]) = m_axes[k].locate(x[k]);
        Corners c;
        for (uint32_t j = 0; j < 8; ++j) {
            UInt32 off(0);
            Float w(1.f);
            for (uint32_t k = 0; k < 3; ++k) {
                bool upper = (j >> (2 - k)) & 1;
                off += idx[k] * m_strides[k];
                if (upper && m_axes[k].n > 1)
                    off += m_strides[k];
                w *= upper ? t[k] : 1.f - t[k];
            }
            c.offset[j] = off;
            c.weight[j] = w;
        }
        return c;
    }

    /// table.rs `band_raw`: one band's matrix interpolated at the corners.
    Matrix16 band_raw(const Corners &c, const UInt32 &band, Mask active) const {
        Matrix16 m(0.f);
        UInt32 base = band * m_strides[3];
        for (size_t k = 0; k < 8; ++k) {
            UInt32 at = c.offset[k] + base;
            if (m_entries == 16) {
                Matrix16 v = m_half.size() ? Matrix16(dr::gather<dr::Array<Half, 16>>(m_half, at / 16u, active))
                                           : dr::gather<Matrix16>(m_single, at / 16u, active);
                for (size_t e = 0; e < 16; ++e)
                    m[e] += c.weight[k] * v[e];
            } else {
                Float v = m_half.size() ? Float(dr::gather<Half>(m_half, at, active))
                                        : dr::gather<Float>(m_single, at, active);
                m[0] += c.weight[k] * v;
            }
        }
        return m;
    }

    /// table.rs `validate`: NaN M00 zeroes the matrix, other NaN count as 0, M00 ≥ 0.
    static Matrix16 validate(Matrix16 m) {
        Mask bad = dr::isnan(m[0]);
        for (size_t e = 0; e < 16; ++e)
            m[e] = dr::select(bad || dr::isnan(m[e]), 0.f, m[e]);
        m[0] = dr::maximum(m[0], 0.f);
        return m;
    }

    /// table.rs `lookup` at one wavelength.
    Matrix16 lookup(const Corners &c, const Float64 &lambda, Mask active) const {
        auto [band, t] = m_axes[3].locate(lambda);
        Matrix16 lo = band_raw(c, band, active);
        if (m_axes[3].n == 1)
            return validate(lo);
        Matrix16 hi = band_raw(c, band + 1u, active);
        Matrix16 m;
        for (size_t e = 0; e < 16; ++e)
            m[e] = (1.f - t) * lo[e] + t * hi[e];
        return validate(m);
    }

    /// bsdf.rs `matrices`: per channel the interpolated matrix, on Mitsuba's
    /// Stokes bases when polarized.
    Mats matrices(const Vector3d &a, const Vector3d &b, const Frame &f, const Wavelength &wl,
                  Mask active) const {
        Float64 theta_h = dr::atan2(dr::sqrt(f.h.x() * f.h.x() + f.h.y() * f.h.y()), f.h.z());
        Float64 theta_d = dr::atan2(norm3(a - b), norm3(a + b));
        Float64 phi_d = dr::atan2(dot3(f.b, f.d), dot3(f.t, f.d));
        Corners c = corners(phi_d, theta_d, theta_h);
        Mats mats;
        if (m_fixed_wavelength) {
            Matrix16 m = lookup(c, m_wavelength, active);
            for (size_t ch = 0; ch < Channels; ++ch)
                mats[ch] = m;
        } else if constexpr (is_spectral_v<Spectrum>) {
            uint32_t nb = m_axes[3].n;
            if (nb > 1 && nb <= 2 * Channels) {
                // Each band interpolated once (the wavelengths' band pairs are
                // among them): fewer gathers than a pair per wavelength, and
                // the same values as `lookup`, selected per lane.
                std::vector<Matrix16> bands;
                for (uint32_t k = 0; k < nb; ++k)
                    bands.push_back(band_raw(c, UInt32(k), active));
                for (size_t ch = 0; ch < Channels; ++ch) {
                    auto [band, t] = m_axes[3].locate(Float64(wl[ch]));
                    Matrix16 lo = bands[0], hi = bands[1];
                    for (uint32_t k = 1; k + 1 < nb; ++k) {
                        Mask here = band == k;
                        lo = dr::select(here, bands[k], lo);
                        hi = dr::select(here, bands[k + 1], hi);
                    }
                    Matrix16 m;
                    for (size_t e = 0; e < 16; ++e)
                        m[e] = (1.f - t) * lo[e] + t * hi[e];
                    mats[ch] = validate(m);
                }
            } else {
                for (size_t ch = 0; ch < Channels; ++ch)
                    mats[ch] = lookup(c, Float64(wl[ch]), active);
            }
        } else if (m_integrated) {
            // Channels pre-integrated at load: one slice per channel.
            for (size_t ch = 0; ch < Channels; ++ch)
                mats[ch] = band_raw(c, UInt32((uint32_t) ch), active);
        } else {
            // RGB and mono: the bands weighted by the colour matching functions.
            dr::Array<dr::Array<Float64, 16>, Channels> acc(0.0);
            for (uint32_t band = 0; band < m_axes[3].n; ++band) {
                Matrix16 m = validate(band_raw(c, UInt32(band), active));
                for (size_t ch = 0; ch < Channels; ++ch) {
                    Float64 w = dr::gather<Float64>(m_band_weights, UInt32(3 * band + (uint32_t) ch));
                    for (size_t e = 0; e < 16; ++e)
                        acc[ch][e] += w * Float64(m[e]);
                }
            }
            for (size_t ch = 0; ch < Channels; ++ch)
                for (size_t e = 0; e < 16; ++e)
                    mats[ch][e] = Float(acc[ch][e]);
        }
        if constexpr (Polarized) {
            // Table frames: x = normalize(d × propagation direction) (bsdf.rs).
            Vector3d x_in = normalize_exact(cross3(f.d, a)), x_out = normalize_exact(cross3(f.d, b));
            auto [ci, si] = rotator(-a, x_in, stokes_basis(-a));
            auto [co, so] = rotator(b, x_out, stokes_basis(b));
            for (size_t ch = 0; ch < Channels; ++ch)
                rotate_basis(mats[ch], ci, si, co, so);
        }
        return mats;
    }

    /// mueller.rs `stokes_basis` (Mitsuba's, Duff et al. 2017), same roundings.
    static Vector3d stokes_basis(const Vector3d &w) {
        Float64 sign = dr::select(dr::sign(w.z()) < 0.0, -1.0, 1.0);
        Float64 a = -1.0 / (sign + w.z()), b = w.x() * w.y() * a;
        return Vector3d(1.0 + sign * w.x() * w.x() * a, sign * b, -sign * w.x());
    }

    /// mueller.rs `Rotator::between`: (cos 2θ, sin 2θ).
    static std::pair<Float64, Float64> rotator(const Vector3d &fwd, const Vector3d &cur, const Vector3d &tgt) {
        Float64 c = dot3(cur, tgt), s = dot3(fwd, cross3(cur, tgt));
        Float64 r2 = c * c + s * s;
        Mask64 degenerate = (r2 == 0.0) || !dr::isfinite(r2);
        return { dr::select(degenerate, 1.0, (c * c - s * s) / r2), dr::select(degenerate, 0.0, 2.0 * c * s / r2) };
    }

    /// mueller.rs `rotate_basis`: R_out · M · R_inᵀ, in float64.
    static void rotate_basis(Matrix16 &m, const Float64 &ci, const Float64 &si, const Float64 &co,
                             const Float64 &so) {
        for (size_t row = 0; row < 4; ++row) {
            Float64 a(m[row * 4 + 1]), b(m[row * 4 + 2]);
            m[row * 4 + 1] = Float(a * ci + b * si);
            m[row * 4 + 2] = Float(-a * si + b * ci);
        }
        for (size_t col = 0; col < 4; ++col) {
            Float64 a(m[4 + col]), b(m[8 + col]);
            m[4 + col] = Float(co * a + so * b);
            m[8 + col] = Float(-so * a + co * b);
        }
    }

    /// bsdf.rs `eval_unit`. Ordinary lanes are straight-line code, so AD
    /// flows through them; where the frame is degenerate (h = n or a = b, a
    /// set of measure zero, where no gradient is defined) the value is the
    /// mean over approach directions, a loop over those lanes alone on
    /// detached directions (AD through a symbolic loop would lose every lane's
    /// gradient).
    Mats eval_unit(const Vector3d &wi, const Vector3d &wo, const Wavelength &wl, bool radiance,
                   Mask active) const {
        Vector3d a = radiance ? wo : wi, b = radiance ? wi : wo;
        Frame f0 = frame(a, b, Float64(0.0), Float64(1.0));
        Mats value = matrices(a, b, f0, wl, active);
        Mask degenerate = active && Mask(f0.degenerate);
        uint32_t k = m_degenerate_samples;
        Vector3d da = dr::detach(a), db = dr::detach(b);
        Wavelength dwl = dr::detach(wl);
        using Acc = dr::Array<dr::Array<Float64, 16>, Channels>;
        auto [j, acc] = dr::while_loop(
            dr::make_tuple(UInt32(0), dr::zeros<Acc>()),
            [&](UInt32 &j, Acc &) { return degenerate && j < k; },
            [&](UInt32 &j, Acc &acc) {
                Float64 psi = 2.0 * dr::Pi<double> * Float64(j) / (double) k;
                auto [sp, cp] = dr::sincos(psi);
                Mats m = matrices(da, db, frame(da, db, sp, cp), dwl, degenerate);
                for (size_t ch = 0; ch < Channels; ++ch)
                    for (size_t e = 0; e < 16; ++e)
                        acc[ch][e] += Float64(m[ch][e]) * (1.0 / (double) k);
                j += 1u;
            },
            "pbrdf::degenerate_mean");
        for (size_t ch = 0; ch < Channels; ++ch)
            for (size_t e = 0; e < 16; ++e)
                value[ch][e] = dr::select(degenerate, Float(acc[ch][e]), value[ch][e]);
        Float cos_o = Float(wo.z());
        Mats out;
        for (size_t ch = 0; ch < Channels; ++ch)
            for (size_t e = 0; e < 16; ++e)
                out[ch][e] = dr::select(active, value[ch][e] * cos_o, 0.f);
        return out;
    }

    // --- The sampling proxy (sampling.rs), in float64.

    Float64 ggx_d(const Vector3d &m) const {
        Float64 a2 = m_alpha * m_alpha;
        Float64 k = (m.x() * m.x() + m.y() * m.y()) / a2 + m.z() * m.z();
        Float64 d = 1.0 / (dr::Pi<double> * a2 * k * k);
        return dr::select(d * m.z() > PBRDF_GGX_D_MIN, d, 0.0);
    }

    Float64 ggx_g1(const Vector3d &v, const Vector3d &m) const {
        Float64 xy = m_alpha * m_alpha * (v.x() * v.x() + v.y() * v.y());
        Float64 g = dr::select(xy == 0.0, 1.0, 2.0 / (1.0 + dr::sqrt(1.0 + xy / (v.z() * v.z()))));
        return dr::select(dot3(v, m) * v.z() <= 0.0, 0.0, g);
    }

    Float64 proxy_pdf(const Vector3d &wi, const Vector3d &wo) const {
        Vector3d h = normalize_exact(wi + wo);
        Float64 cosine = wo.z() * dr::InvPi<double>;
        Float64 ggx = ggx_d(h) * ggx_g1(wi, h) * dr::abs(dot3(wi, h)) / wi.z() / (4.0 * dot3(wo, h));
        Float64 w = Float64(m_cosine_weight);
        return dr::select(wi.z() <= 0.0 || wo.z() <= 0.0, 0.0, w * cosine + (1.0 - w) * ggx);
    }

    Float64 sampling_pdf(const Vector3d &wi, const Vector3d &wo) const {
        return m_tabulated ? tab_pdf(wi, wo) : proxy_pdf(wi, wo);
    }

    // --- Tabulated sampling (tabulated.rs), in float64; the CDFs are
    // searched with the float32 random numbers, as in the core.

    struct Tabulated {
        Float64 vers_edges;
        Float marginal, conditional, density, cosine_weight;
        double margin = 0.0;
        uint32_t ni = 1, nh = 1, nphi = 1;
    };

    /// 1 − cos θ, exact near the normal: sin²θ / (1 + cos θ).
    static Float64 vers_of(const Vector3d &v) { return (v.x() * v.x() + v.y() * v.y()) / (1.0 + v.z()); }

    /// (cos, sin) of wi's azimuth, (1, 0) at the normal.
    static std::pair<Float64, Float64> azimuth(const Vector3d &wi) {
        Float64 r = dr::sqrt(wi.x() * wi.x() + wi.y() * wi.y());
        Mask64 on = r > 0.0;
        return { dr::select(on, wi.x() / r, 1.0), dr::select(on, wi.y() / r, 0.0) };
    }

    /// The lower slice around wi's θi and the upper one's weight.
    std::pair<UInt32, Float64> tab_slices(const Vector3d &wi) const {
        double n = (double) m_tab.ni;
        Float64 t = dr::clip(dr::sqrt(vers_of(wi)) * n - 0.5, 0.0, n - 1.0);
        Float64 lo = dr::minimum(dr::floor(t), n - 2.0);
        return { UInt32(lo), t - lo };
    }

    /// tabulated.rs `density_at`: the two slices' mixture in cell (k, j), slices innermost.
    Float64 tab_density(const UInt32 &lo, const Float64 &f, const UInt32 &k, const UInt32 &j, Mask active) const {
        UInt32 at = (k * m_tab.nphi + j) * m_tab.ni + lo;
        return (1.0 - f) * Float64(dr::gather<Float>(m_tab.density, at, active)) +
               f * Float64(dr::gather<Float>(m_tab.density, at + 1u, active));
    }

    /// tabulated.rs `mixture`: the pdf over ωo given the density d over h.
    Float64 tab_mixture(const Vector3d &wo, const Vector3d &h, const Float64 &d) const {
        Float64 w = Float64(m_tab.cosine_weight);
        return w * wo.z() * dr::InvPi<double> + (1.0 - w) * d / (4.0 * dot3(wo, h));
    }

    Float64 tab_pdf(const Vector3d &wi, const Vector3d &wo) const {
        const Tabulated &T = m_tab;
        Vector3d h = normalize_exact(wi + wo);
        Float64 g = dr::sqrt(dr::sqrt(vers_of(h))) * (double) T.nh;
        UInt32 k = UInt32(dr::minimum(dr::floor(g), (double) (T.nh - 1)));
        auto [c, s] = azimuth(wi);
        // Signed zeros made +0, as in the core (atan2 then agrees).
        Float64 py = h.y() * c - h.x() * s, px = h.x() * c + h.y() * s;
        Float64 phi = dr::atan2(dr::select(py == 0.0, 0.0, py), dr::select(px == 0.0, 0.0, px));
        Float64 gj = (phi + dr::Pi<double>) * ((double) T.nphi / (2.0 * dr::Pi<double>));
        UInt32 j = UInt32(dr::minimum(dr::floor(gj), (double) (T.nphi - 1)));
        auto [lo, f] = tab_slices(wi);
        // A NaN bin would gather anywhere: such lanes are masked (their pdf is 0).
        Mask valid = Mask(wi.z() > 0.0 && wo.z() > 0.0 && dr::isfinite(g) && dr::isfinite(gj));
        return dr::select(valid, tab_mixture(wo, h, tab_density(lo, f, k, j, valid)), 0.0);
    }

    /// tabulated.rs `search`: the largest k < n with cdf[offset + k] ≤ u.
    static UInt32 tab_search(const Float &cdf, const UInt32 &offset, uint32_t n, const Float &u, Mask active) {
        UInt32 base(0);
        for (uint32_t len = n; len > 1; len -= len / 2) {
            UInt32 mid = base + len / 2;
            base = dr::select(dr::gather<Float>(cdf, offset + mid, active) <= u, mid, base);
        }
        return base;
    }

    /// tabulated.rs `remainder`.
    Float64 tab_remainder(const Float &cdf, const UInt32 &at, const Float &u, Mask active) const {
        Float64 lo = Float64(dr::gather<Float>(cdf, at, active)), hi = Float64(dr::gather<Float>(cdf, at + 1u, active));
        double m = m_tab.margin;
        return dr::select(hi > lo, dr::clip((Float64(u) - lo) / (hi - lo), m, 1.0 - m), m);
    }

    /// tabulated.rs `sample`, past the cosine lobe's choice: the direction
    /// and its cell's pdf (0 below the horizon).
    std::pair<Vector3d, Float64> tab_sample(const Vector3d &wi, const Float &s1, const Point2f &s2, Mask active) const {
        const Tabulated &T = m_tab;
        auto [lo, f] = tab_slices(wi);
        Float64 w = Float64(T.cosine_weight);
        UInt32 s = dr::select(Mask((Float64(s1) - w) / (1.0 - w) < f), lo + 1u, lo);
        UInt32 m_off = s * (T.nh + 1);
        UInt32 k = tab_search(T.marginal, m_off, T.nh, s2.x(), active);
        UInt32 c_off = (s * T.nh + k) * (T.nphi + 1);
        UInt32 j = tab_search(T.conditional, c_off, T.nphi, s2.y(), active);
        Float64 v0 = dr::gather<Float64>(T.vers_edges, k, active), v1 = dr::gather<Float64>(T.vers_edges, k + 1u, active);
        Float64 v = v0 + tab_remainder(T.marginal, m_off + k, s2.x(), active) * (v1 - v0);
        Float64 cos_t = 1.0 - v, sin_t = dr::sqrt(dr::maximum(v * (2.0 - v), 0.0));
        Float64 phi = -dr::Pi<double> + (Float64(j) + tab_remainder(T.conditional, c_off + j, s2.y(), active)) *
                                            (2.0 * dr::Pi<double> / (double) T.nphi);
        auto [sp, cp] = dr::sincos(phi);
        auto [c, sn] = azimuth(wi);
        Float64 x = sin_t * cp, y = sin_t * sp;
        Vector3d h(x * c - y * sn, x * sn + y * c, cos_t);
        Vector3d wo = h * (2.0 * dot3(wi, h)) - wi;
        return { wo, dr::select(wo.z() > 0.0, tab_mixture(wo, h, tab_density(lo, f, k, j, active)), 0.0) };
    }

    static std::pair<Float64, Float64> square_to_disk_concentric(const Float64 &u0, const Float64 &u1) {
        Float64 x = 2.0 * u0 - 1.0, y = 2.0 * u1 - 1.0;
        Mask64 swap = dr::abs(x) < dr::abs(y);
        Float64 r = dr::select(swap, y, x);
        Float64 phi = dr::select(swap, 0.5 * dr::Pi<double> - 0.25 * dr::Pi<double> * x / y,
                                 0.25 * dr::Pi<double> * y / x);
        auto [s, c] = dr::sincos(phi);
        Mask64 zero = x == 0.0 && y == 0.0;
        return { dr::select(zero, 0.0, r * c), dr::select(zero, 0.0, r * s) };
    }

    static Vector3d square_to_cosine_hemisphere(const Float64 &u0, const Float64 &u1) {
        auto [x, y] = square_to_disk_concentric(u0, u1);
        return Vector3d(x, y, dr::sqrt(dr::maximum(1.0 - x * x - y * y, 0.0)));
    }

    Vector3d sample_visible(const Vector3d &wi, const Float64 &u0, const Float64 &u1) const {
        const Float64 &a = m_alpha;
        Vector3d wp = normalize_exact(Vector3d(a * wi.x(), a * wi.y(), wi.z()));
        Float64 sin2 = wp.x() * wp.x() + wp.y() * wp.y();
        Mask64 straight = sin2 <= PBRDF_VNDF_STRAIGHT_SIN2;
        Float64 inv = 1.0 / dr::sqrt(sin2);
        Float64 sin_phi = dr::select(straight, 0.0, dr::clip(wp.y() * inv, -1.0, 1.0)),
                cos_phi = dr::select(straight, 1.0, dr::clip(wp.x() * inv, -1.0, 1.0));
        Float64 cos_t = wp.z();
        auto [px, py0] = square_to_disk_concentric(u0, u1);
        Float64 s = 0.5 * (1.0 + cos_t);
        Float64 py = (1.0 - s) * dr::sqrt(dr::maximum(1.0 - px * px, 0.0)) + s * py0;
        Float64 pz = dr::sqrt(dr::maximum(1.0 - px * px - py * py, 0.0));
        Float64 sin_t = dr::sqrt(dr::maximum(1.0 - cos_t * cos_t, 0.0));
        Float64 norm = 1.0 / dr::maximum(sin_t * py + cos_t * pz, PBRDF_VNDF_NORM_MIN);
        Float64 sx = (cos_t * py - sin_t * pz) * norm, sy = px * norm;
        Float64 rx = (cos_phi * sx - sin_phi * sy) * a, ry = (sin_phi * sx + cos_phi * sy) * a;
        return normalize_exact(Vector3d(-rx, -ry, 1.0));
    }

    Axis m_axes[4];
    uint32_t m_entries = 16, m_degenerate_samples = 16;
    UInt32 m_strides[4];
    Float m_single;
    Half m_half;
    Float64 m_band_weights, m_wavelength, m_alpha;
    Float m_cosine_weight;
    Tabulated m_tab;
    bool m_tabulated = false;
    bool m_fixed_wavelength = false;
    bool m_integrated = false;
};

NAMESPACE_END(mitsuba)

// The symbolic path of the `pbrdf` plugin's JIT variants: the Rust core's
// eval / pdf / sample (rust/src/bsdf.rs, sampling.rs, tabulated.rs, table.rs,
// rusinkiewicz.rs, mueller.rs) written in Dr.Jit operations in the variant's
// own Float, so that it fuses into Mitsuba's kernels and runs at float32
// speed. Dr.Jit code cannot call host code inside a kernel, so this is the
// one place the math exists twice. It is not a bit-for-bit mirror: its
// stability comes from well-conditioned formulas (θ = atan2 of a sine and a
// cosine, never acos), and the tests hold it and the core each to the float64
// reference (python_tests/reference.py) within the float32 error bound, and
// its sampling to chi-square. The table, its grids and every parameter are
// kernel inputs (evaluated or opaque arrays), never literals, so changing
// them does not recompile; only the table's shape and axis kinds are compiled
// in. The core's thresholds and axis kinds come through pbrdf.h.
//
// CUDA lowers dr::rcp and dr::rsqrt to approximate instructions (rcp.approx,
// 1 ulp; rsqrt.approx, 2 ulp; both flush subnormals), Dr.Jit's trigonometric
// functions are its own polynomials on every backend: so the kernels divide
// instead of dr::rcp and follow each dr::rsqrt with a Newton step, and LLVM's
// results bound CUDA's (python_tests/test_jit_path.py checks the source).

#pragma once

#include <mitsuba/core/vector.h>
#include <mitsuba/core/warp.h>
#include <mitsuba/render/microfacet.h>
#include <mitsuba/render/mueller.h>
#include <drjit/tensor.h>
#include <drjit/while_loop.h>

#include <pbrdf.h>

#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <tuple>
#include <utility>
#include <vector>

NAMESPACE_BEGIN(mitsuba)

template <typename Float, typename Spectrum> class PbrdfJit {
public:
    MI_IMPORT_CORE_TYPES()
    using UnpolarizedSpectrum = unpolarized_spectrum_t<Spectrum>;
    using Wavelength = wavelength_t<Spectrum>;
    using Half = dr::float16_array_t<Float>;
    static constexpr size_t Channels = dr::size_v<UnpolarizedSpectrum>;
    static constexpr bool Polarized = is_polarized_v<Spectrum>;
    /// Matrix entries per node: unpolarized variants carry M00 alone.
    static constexpr size_t Entries = Polarized ? 16 : 1;
    /// One channel's matrix, row-major.
    using Matrix = dr::Array<Float, Entries>;
    using Mats = dr::Array<Matrix, Channels>;

    PbrdfJit(const PbrdfTableView &v, float alpha, float cosine_weight, float wavelength) {
        if (v.entries != Entries)
            Throw("pbrdf: the core holds %zu entries per node for a variant that needs %zu", v.entries, Entries);
        for (size_t k = 0; k < 4; ++k) {
            const PbrdfAxis &a = v.axes[k];
            std::vector<float> values(a.values, a.values + a.len);
            m_axes[k] = { dr::load<Float>(values.data(), a.len), (uint32_t) a.len, a.spacing,
                          dr::opaque<Float>((float) a.values[0]), dr::opaque<Float>((float) a.inv_step) };
        }
        for (size_t k = 0; k < 4; ++k)
            m_strides[k] = dr::opaque<UInt32>((uint32_t) v.strides[k]);
        {
            // One device copy per table: the BSDFs on one file and layout share it.
            std::lock_guard<std::mutex> guard(devices_mutex());
            m_key = Key(v.identity, v.len, v.precision, v.band_weights != nullptr);
            auto [it, fresh] = devices().try_emplace(m_key);
            if (fresh) {
                try {
                    if (v.precision == PBRDF_PRECISION_HALF) {
                        it->second.half = dr::load<Half>((const dr::half *) v.data, v.len);
                    } else {
                        size_t shape[5] = { v.axes[0].len, v.axes[1].len, v.axes[2].len, v.strides[2] / v.entries,
                                            v.entries };
                        it->second.data = TensorXf(dr::load<Float>((const float *) v.data, v.len), 5, shape);
                    }
                } catch (...) {
                    devices().erase(it);
                    throw;
                }
            }
            ++it->second.users;
            data = it->second.data;
            m_half = it->second.half;
            m_shared = true;
        }
        if (v.band_weights) {
            std::vector<float> w(v.band_weights, v.band_weights + 3 * v.axes[3].len);
            m_band_weights = dr::load<Float>(w.data(), w.size());
        }
        // RGB and mono without a fixed wavelength: a view without band
        // weights holds the bands integrated into the channels (pbrdf.h).
        m_integrated = !is_spectral_v<Spectrum> && !v.band_weights && !(wavelength > 0.f);
        m_degenerate_samples = (uint32_t) v.degenerate_samples;
        m_wavelength = dr::opaque<Float>(wavelength);
        m_fixed_wavelength = wavelength > 0.f;
        set_sampling(alpha, cosine_weight);
    }

    ~PbrdfJit() { unshare(); }
    PbrdfJit(const PbrdfJit &) = delete; // one user of the shared table each
    PbrdfJit &operator=(const PbrdfJit &) = delete;

    /// The table as held (φd, θd, θh, bands or channels, entries) in single
    /// precision: a scene parameter of the AD variants, read by every kernel
    /// (empty for a half-precision table).
    TensorXf data;

    /// Called once `data` is assigned: it is this BSDF's own from now on.
    /// (Dr.Jit arrays are values, so an assignment never changed the other
    /// BSDFs' table; here the shared copy stops counting this one as a user
    /// and is freed with its last.)
    void unshare() {
        if (!m_shared)
            return;
        std::lock_guard<std::mutex> guard(devices_mutex());
        auto it = devices().find(m_key);
        if (it != devices().end() && --it->second.users == 0)
            devices().erase(it);
        m_shared = false;
    }

    /// Samples with the core's tabulated distributions (copied) instead of the proxy.
    void set_tabulated(const PbrdfTabulatedView &v) {
        m_tab.ni = (uint32_t) v.n_theta_i;
        m_tab.nh = (uint32_t) v.n_theta_h;
        m_tab.nphi = (uint32_t) v.n_phi;
        std::vector<float> edges(v.vers_edges, v.vers_edges + v.n_theta_h + 1);
        m_tab.vers_edges = dr::load<Float>(edges.data(), edges.size());
        m_tab.marginal = dr::load<Float>(v.marginal, v.n_theta_i * (v.n_theta_h + 1));
        m_tab.conditional = dr::load<Float>(v.conditional, v.n_theta_i * v.n_theta_h * (v.n_phi + 1));
        m_tab.density = dr::load<Float>(v.density, v.n_theta_i * v.n_theta_h * v.n_phi);
        m_tab.cosine_weight = dr::opaque<Float>(v.cosine_weight);
        m_tab.margin = (float) v.margin;
        m_tabulated = true;
    }

    void set_sampling(float alpha, float cosine_weight) {
        m_alpha = dr::opaque<Float>(alpha);
        m_cosine_weight = dr::opaque<Float>(cosine_weight);
    }

    /// BSDF·cosθo: per channel the matrix on Mitsuba's Stokes bases (M00
    /// alone when unpolarized). `radiance` selects the transport mode.
    Mats eval(const Vector3f &wi_, const Vector3f &wo_, const Wavelength &wl, bool radiance,
              Mask active) const {
        auto [wi, ok_i] = unit(wi_);
        auto [wo, ok_o] = unit(wo_);
        return eval_unit(wi, wo, wl, radiance, active && ok_i && ok_o && wi.z() > 0.f && wo.z() > 0.f);
    }

    Float pdf(const Vector3f &wi_, const Vector3f &wo_, Mask active) const {
        auto [wi, ok_i] = unit(wi_);
        auto [wo, ok_o] = unit(wo_);
        return dr::select(active && ok_i && ok_o, sampling_pdf(wi, wo), 0.f);
    }

    struct Sample { Vector3f wo; Float pdf; Mats weight; };

    Sample sample(const Vector3f &wi_, const Float &s1, const Point2f &s2, const Wavelength &wl,
                  bool radiance, Mask active) const {
        auto [wi, ok] = unit(wi_);
        Mask go = active && ok && wi.z() > 0.f && dr::isfinite(s1) && dr::all(dr::isfinite(s2));
        Vector3f cosine = warp::square_to_cosine_hemisphere(s2);
        Vector3f wo;
        Float pdf;
        if (m_tabulated) {
            // The pdf is pdf()'s at the sampled direction, so that MIS weights agree with it.
            wo = dr::select(s1 < m_tab.cosine_weight, cosine, tab_sample(wi, s1, s2, go));
            pdf = tab_pdf(wi, wo);
        } else {
            Normal3f m = proxy().sample(wi, s2).first;
            wo = dr::select(s1 < m_cosine_weight, cosine, reflect(wi, Vector3f(m)));
            pdf = proxy_pdf(wi, wo);
        }
        go &= dr::all(dr::isfinite(wo));
        Mask positive = go && pdf > 0.f;
        Sample s;
        s.wo = dr::select(go, wo, 0.f);
        s.pdf = dr::select(positive, pdf, 0.f);
        s.weight = eval_unit(wi, wo, wl, radiance, positive);
        Float inv = 1.f / pdf; // a division: CUDA's rcp is approximate and flushes subnormals
        for (size_t c = 0; c < Channels; ++c)
            s.weight[c] = dr::select(positive, s.weight[c] * inv, 0.f);
        return s;
    }

private:
    struct Axis {
        Float values;
        uint32_t n = 1, spacing = 0;
        Float x0, inv_step;

        /// The largest i ≤ n − 2 with values[i] < x, and the clamped weight of
        /// node i + 1 (grid.rs `locate`).
        std::pair<UInt32, Float> locate(Float x) const {
            if (n == 1)
                return { UInt32(0), Float(0.f) };
            uint32_t last = n - 2;
            x = dr::select(dr::isnan(x), x0, x); // a NaN index would gather anywhere
            UInt32 i;
            if (spacing == PBRDF_SPACING_IRREGULAR) {
                UInt32 base(0);
                for (uint32_t len = n; len > 1; len -= len / 2) {
                    UInt32 mid = base + len / 2;
                    base = dr::select(dr::gather<Float>(values, mid) < x, mid, base);
                }
                UInt32 count = base + dr::select(dr::gather<Float>(values, base) < x, 1u, 0u);
                i = dr::minimum(dr::select(count > 0u, count - 1u, 0u), last);
            } else {
                Float g = spacing == PBRDF_SPACING_UNIFORM ? (x - x0) * inv_step
                                                           : dr::sqrt(dr::maximum(x, 0.f)) * inv_step;
                i = UInt32(dr::clip(dr::floor(g), 0.f, (float) last));
                // One step each way settles the guess (the core reports O(1)
                // spacings only where it is at most one cell off).
                i = dr::select(i > 0u && !(dr::gather<Float>(values, i) < x), i - 1u, i);
                i = dr::select(i < last && dr::gather<Float>(values, i + 1u) < x, i + 1u, i);
            }
            Float lo = dr::gather<Float>(values, i), hi = dr::gather<Float>(values, i + 1u);
            return { i, dr::clip((x - lo) / (hi - lo), 0.f, 1.f) };
        }
    };

    /// A unit direction; false for NaN, ±Inf and zero input, which become
    /// the normal: every later index (a table cell, a sampling bin) is then
    /// in range even where the lane's result is masked. Subnormal components
    /// count as zero, as in the core and on GPUs (which flush them). Any
    /// other finite length works: an exact power-of-two scale keeps the
    /// squared norm in range, its smaller terms clear of float32 underflow.
    static std::pair<Vector3f, Mask> unit(const Vector3f &v_) {
        Vector3f w = dr::select(dr::abs(v_) < std::numeric_limits<float>::min(), 0.f, v_);
        Float big = dr::max(dr::abs(w));
        Vector3f v = w * dr::select(big < 0x1p-50f, 0x1p100f, dr::select(big > 0x1p60f, 0x1p-100f, 1.f));
        Float l2 = dr::squared_norm(v);
        Mask ok = dr::isfinite(l2) && l2 > 0.f;
        Vector3f u = v * dr::rsqrt(dr::select(ok, l2, 1.f));
        // One Newton step on the length: the half vector of two directions
        // amplifies their length errors by tan θd.
        u *= dr::fnmadd(0.5f, dr::squared_norm(u), 1.5f);
        return { dr::select(ok, u, Vector3f(0.f, 0.f, 1.f)), ok };
    }

    struct Frame { Vector3f h, b, t, d; Mask degenerate; };

    /// rusinkiewicz.rs `frame`, with (sin ψ, cos ψ) choosing degenerate frames.
    /// Where a branch is not taken its input is made safe: a zero vector's
    /// normalization would give AD an infinite derivative (times 0: NaN).
    static Frame frame(const Vector3f &i, const Vector3f &o, const Float &sp, const Float &cp) {
        const float eps2 = (float) PBRDF_DEGENERATE_LENGTH2;
        const Vector3f safe(1.f, 0.f, 0.f);
        Vector3f h = dr::normalize(i + o);
        Vector3f nxh(-h.y(), h.x(), 0.f);
        Mask deg_h = dr::squared_norm(nxh) <= eps2;
        Vector3f b = dr::select(deg_h, Vector3f(-sp, cp, 0.f), dr::normalize(dr::select(deg_h, safe, nxh)));
        Vector3f t = dr::normalize(dr::cross(b, h));
        Vector3f diff = i - o;
        Mask deg_d = dr::squared_norm(diff) <= eps2;
        Vector3f d = dr::select(deg_d, t * cp + b * sp, dr::normalize(dr::select(deg_d, safe, diff)));
        return { h, b, t, d, deg_h || deg_d };
    }

    /// The 8 corners' element offsets and weights of the (φd, θd, θh) cell.
    struct Corners {
        dr::Array<UInt32, 8> offset;
        dr::Array<Float, 8> weight;
        DRJIT_STRUCT(Corners, offset, weight)
    };

    Corners corners(const Float &phi_d, const Float &theta_d, const Float &theta_h) const {
        Float x[3] = { phi_d, theta_d, theta_h };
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

    /// table.rs `band_raw`: one band's matrix interpolated at the corners,
    /// from `table` (the data, or its detached copy).
    Matrix band_raw(const Float &table, const Corners &c, const UInt32 &band, Mask active) const {
        Matrix m(0.f);
        UInt32 base = band * m_strides[3];
        for (size_t k = 0; k < 8; ++k) {
            UInt32 at = c.offset[k] + base;
            Matrix v;
            if constexpr (Entries == 16) // one packet gather per corner
                v = m_half.size() ? Matrix(dr::gather<dr::Array<Half, 16>>(m_half, at / 16u, active))
                                  : dr::gather<Matrix>(table, at / 16u, active);
            else
                v = Matrix(m_half.size() ? Float(dr::gather<Half>(m_half, at, active)) : dr::gather<Float>(table, at, active));
            m = dr::fmadd(c.weight[k], v, m);
        }
        return m;
    }

    /// table.rs `validate`: NaN M00 zeroes the matrix, other NaN count as 0, M00 ≥ 0.
    /// In AD variants the clamp passes its gradient straight through: an
    /// M00 an optimizer pushed below zero renders as 0 and still learns.
    static Matrix validate(Matrix m) {
        Mask bad = dr::isnan(m[0]);
        for (size_t e = 0; e < Entries; ++e)
            m[e] = dr::select(bad || dr::isnan(m[e]), 0.f, m[e]);
        if constexpr (dr::is_diff_v<Float>)
            m[0] = m[0] + dr::detach(dr::maximum(m[0], 0.f) - m[0]); // exactly max(m0, 0)
        else
            m[0] = dr::maximum(m[0], 0.f);
        return m;
    }

    static Matrix lerp(const Matrix &lo, const Matrix &hi, const Float &t) { return dr::fmadd(t, hi - lo, lo); }

    /// table.rs `lookup` at one wavelength.
    Matrix lookup(const Float &table, const Corners &c, const Float &lambda, Mask active) const {
        auto [band, t] = m_axes[3].locate(lambda);
        Matrix lo = band_raw(table, c, band, active);
        if (m_axes[3].n == 1)
            return validate(lo);
        return validate(lerp(lo, band_raw(table, c, band + 1u, active), t));
    }

    /// bsdf.rs `matrices`: per channel the interpolated matrix, on Mitsuba's
    /// Stokes bases when polarized; with `band_loop` the spectral bands are
    /// read in a loop (one band's code in the kernel), else unrolled.
    Mats matrices(const Float &table, const Vector3f &a, const Vector3f &b, const Frame &f, const Wavelength &wl,
                  Mask active, bool band_loop = true) const {
        // Square roots kept off 0 (by 1e-15 rad at most), where their derivative is infinite.
        Float theta_h = dr::atan2(dr::sqrt(dr::maximum(dr::square(f.h.x()) + dr::square(f.h.y()), 1e-30f)), f.h.z());
        Float theta_d = dr::atan2(dr::sqrt(dr::maximum(dr::squared_norm(a - b), 1e-30f)), dr::norm(a + b));
        Float phi_d = dr::atan2(dr::dot(f.b, f.d), dr::dot(f.t, f.d));
        Corners c = corners(phi_d, theta_d, theta_h);
        Mats mats;
        if (m_fixed_wavelength) {
            Matrix m = lookup(table, c, m_wavelength, active);
            for (size_t ch = 0; ch < Channels; ++ch)
                mats[ch] = m;
        } else if constexpr (is_spectral_v<Spectrum>) {
            uint32_t nb = m_axes[3].n;
            if (nb > 1 && nb <= 2 * Channels && !band_loop) {
                // Each band interpolated once (the wavelengths' band pairs are
                // among them): fewer gathers than a pair per wavelength.
                std::vector<Matrix> bands;
                for (uint32_t k = 0; k < nb; ++k)
                    bands.push_back(band_raw(table, c, UInt32(k), active));
                for (size_t ch = 0; ch < Channels; ++ch) {
                    auto [band, t] = m_axes[3].locate(wl[ch]);
                    Matrix lo = bands[0], hi = bands[1];
                    for (uint32_t k = 1; k + 1 < nb; ++k) {
                        Mask here = band == k;
                        lo = dr::select(here, bands[k], lo);
                        hi = dr::select(here, bands[k + 1], hi);
                    }
                    mats[ch] = validate(lerp(lo, hi, t));
                }
            } else if (nb > 1 && nb <= 2 * Channels) {
                // The same in a loop over the bands, so that the kernels hold
                // one band's code (and one band's accumulators): each channel
                // adds its pair's two bands with their weights (NaN in either
                // reaches it, as in `lookup`).
                UInt32 lo[Channels];
                Float t[Channels];
                for (size_t ch = 0; ch < Channels; ++ch)
                    std::tie(lo[ch], t[ch]) = m_axes[3].locate(wl[ch]);
                auto state = std::make_tuple(UInt32(0), dr::zeros<Mats>(), c);
                auto out = sum_loop(
                    std::move(state), [=](const UInt32 &k, const Mats &, const Corners &) { return active && k < nb; },
                    [=](UInt32 &k, Mats &acc, Corners &c) {
                        Matrix m = band_raw(table, c, k, active);
                        for (size_t ch = 0; ch < Channels; ++ch) {
                            Mask is_lo = k == lo[ch], is_hi = k == lo[ch] + 1u;
                            Float w = dr::select(is_hi, t[ch], 1.f - t[ch]);
                            acc[ch] = dr::select(is_lo || is_hi, dr::fmadd(w, m, acc[ch]), acc[ch]);
                        }
                        k += 1u;
                    },
                    "pbrdf::bands");
                for (size_t ch = 0; ch < Channels; ++ch)
                    mats[ch] = validate(std::get<1>(out)[ch]);
            } else {
                for (size_t ch = 0; ch < Channels; ++ch)
                    mats[ch] = lookup(table, c, wl[ch], active);
            }
        } else if (m_integrated) {
            // Channels pre-integrated at load: one slice per channel, as the core
            // holds them (no M00 rule: an out-of-gamut colour's channel may be negative).
            for (size_t ch = 0; ch < Channels; ++ch)
                mats[ch] = band_raw(table, c, UInt32((uint32_t) ch), active);
        } else {
            // RGB and mono: the bands weighted by the colour matching functions.
            mats = dr::zeros<Mats>();
            for (uint32_t band = 0; band < m_axes[3].n; ++band) {
                Matrix m = validate(band_raw(table, c, UInt32(band), active));
                for (size_t ch = 0; ch < Channels; ++ch)
                    mats[ch] = dr::fmadd(dr::gather<Float>(m_band_weights, UInt32(3 * band + (uint32_t) ch)), m, mats[ch]);
            }
        }
        if constexpr (Polarized) {
            // Table frames: x = normalize(d × propagation direction) (bsdf.rs).
            auto [ci, si] = rotator(-a, dr::normalize(dr::cross(f.d, a)), mueller::stokes_basis(-a));
            auto [co, so] = rotator(b, dr::normalize(dr::cross(f.d, b)), mueller::stokes_basis(b));
            for (size_t ch = 0; ch < Channels; ++ch)
                rotate_basis(mats[ch], ci, si, co, so);
        }
        return mats;
    }

    /// mueller.rs `Rotator::between`: (cos 2θ, sin 2θ) of the rotation about
    /// `fwd` taking `cur` to `tgt`, without trigonometry.
    static std::pair<Float, Float> rotator(const Vector3f &fwd, const Vector3f &cur, const Vector3f &tgt) {
        Float c = dr::dot(cur, tgt), s = dr::dot(fwd, dr::cross(cur, tgt));
        Float r2 = dr::square(c) + dr::square(s);
        Mask degenerate = (r2 == 0.f) || !dr::isfinite(r2);
        Float inv = 1.f / dr::select(degenerate, 1.f, r2);
        return { dr::select(degenerate, 1.f, (c * c - s * s) * inv), dr::select(degenerate, 0.f, 2.f * c * s * inv) };
    }

    /// mueller.rs `rotate_basis`: R_out · M · R_inᵀ, touching only rows and
    /// columns 1 and 2.
    static void rotate_basis(Matrix &m, const Float &ci, const Float &si, const Float &co, const Float &so) {
        for (size_t row = 0; row < 4; ++row) {
            Float a = m[row * 4 + 1], b = m[row * 4 + 2];
            m[row * 4 + 1] = a * ci + b * si;
            m[row * 4 + 2] = b * ci - a * si;
        }
        for (size_t col = 0; col < 4; ++col) {
            Float a = m[4 + col], b = m[8 + col];
            m[4 + col] = co * a + so * b;
            m[8 + col] = co * b - so * a;
        }
    }

    /// bsdf.rs `eval_unit`. Where the frame is degenerate (h = n or a = b,
    /// a set of measure zero) the value is the mean over k approach
    /// directions; elsewhere one lookup. Both are one loop around the one
    /// copy of the lookup, run k times on degenerate lanes and once on the
    /// others, so that the kernels hold the lookup once; the loop is a sum,
    /// and derivatives with respect to the directions flow through it in
    /// both modes (`sum_loop`). A differentiable table takes straight-line
    /// code instead, with the mean over detached inputs (no derivative at
    /// degenerate lanes): forward mode through a symbolic loop propagates
    /// from the arrays it reads along all their edges, and the table is read
    /// by every BSDF call of a path (Dr.Jit then stops at Mitsuba's isolated
    /// gradient scope).
    Mats eval_unit(const Vector3f &wi, const Vector3f &wo, const Wavelength &wl, bool radiance, Mask active) const {
        Vector3f a = radiance ? wo : wi, b = radiance ? wi : wo;
        const Float &table = data.array();
        Frame f0 = frame(a, b, Float(0.f), Float(1.f));
        Mask degenerate = active && f0.degenerate;
        uint32_t k = m_degenerate_samples;
        Mats sum;
        if (dr::grad_enabled(table)) {
            sum = looped_sum(dr::detach(table), dr::detach(a), dr::detach(b), dr::detach(wl),
                             dr::select(degenerate, k, 0u), degenerate, active);
            Mats value = matrices(table, a, b, f0, wl, active, false);
            for (size_t ch = 0; ch < Channels; ++ch)
                sum[ch] = dr::select(degenerate, sum[ch], value[ch]);
        } else {
            sum = looped_sum(table, a, b, wl, dr::select(degenerate, k, 1u), degenerate, active);
        }
        Float scale = dr::select(degenerate, 1.f / (float) k, 1.f) * wo.z();
        Mats out;
        for (size_t ch = 0; ch < Channels; ++ch)
            out[ch] = dr::select(active, sum[ch] * scale, 0.f);
        return out;
    }

    /// The sum of `count` lookups per lane, with the frame turned by 2π j/k
    /// at lookup j on degenerate lanes (at 0 elsewhere).
    Mats looped_sum(const Float &table, const Vector3f &a, const Vector3f &b, const Wavelength &wl,
                    const UInt32 &count, const Mask &degenerate, const Mask &active) const {
        uint32_t k = m_degenerate_samples;
        // Symbolic even where the caller turned symbolic loops off (Mitsuba's
        // C++ integrators do in their gradient passes): an evaluated loop
        // would end the kernel at every query.
        dr::scoped_set_flag symbolic(JitFlag::SymbolicLoops, true);
        // The directions travel as loop state (unchanged by the body): as
        // implicit inputs, forward mode would carry their derivative twice.
        auto [j, acc, la, lb, lwl] = sum_loop(
            std::make_tuple(UInt32(0), dr::zeros<Mats>(), a, b, wl),
            // By value (and `this`, which the scene keeps alive): reverse
            // mode runs the body again after this returns.
            [=](const UInt32 &j, const Mats &, const Vector3f &, const Vector3f &, const Wavelength &) {
                return active && j < count;
            },
            [=](UInt32 &j, Mats &acc, Vector3f &a, Vector3f &b, Wavelength &wl) {
                auto [sp, cp] = dr::sincos(Float(j) * (2.f * dr::Pi<float> / (float) k));
                Frame f = frame(a, b, dr::select(degenerate, sp, 0.f), dr::select(degenerate, cp, 1.f));
                acc += matrices(table, a, b, f, wl, active);
                j += 1u;
            },
            "pbrdf::lookup");
        return acc;
    }

    /// A symbolic loop whose state other than its counters only accumulates
    /// sums (acc += f(inputs, j)). Dr.Jit differentiates such a loop in
    /// reverse mode by running the body again with the output's adjoint
    /// (`max_iterations` = −1, its "sum-style" path); its C++ `while_loop`
    /// asks for no reverse mode (0), so this calls `ad_loop` as that does.
    template <typename State, typename Cond, typename Body>
    static State sum_loop(State state, Cond cond, Body body, const char *name) {
        struct Payload {
            State state;
            Cond cond;
            Body body;
            Mask active;
        };
        ad_loop_read read = [](void *p, dr::vector<uint64_t> &indices) {
            dr::detail::collect_indices<true>(((Payload *) p)->state, indices);
        };
        ad_loop_write write = [](void *p, const dr::vector<uint64_t> &indices, bool) {
            dr::detail::update_indices(((Payload *) p)->state, indices);
        };
        ad_loop_cond cond_cb = [](void *p) -> uint32_t {
            Payload *q = (Payload *) p;
            q->active = std::apply([&](auto &...v) { return q->cond(v...); }, q->state);
            return q->active.index();
        };
        ad_loop_body body_cb = [](void *p) {
            Payload *q = (Payload *) p;
            std::apply([&](auto &...v) { q->body(v...); }, q->state);
        };
        ad_loop_delete del = [](void *p) { delete (Payload *) p; };
        // State the body leaves unchanged (the directions) must be seen as
        // such, or reverse mode takes it for an output too: Dr.Jit folds it
        // only with loop optimization on (its default).
        dr::scoped_set_flag optimize(JitFlag::OptimizeLoops, true);
        std::unique_ptr<Payload> payload(new Payload{ std::move(state), std::move(cond), std::move(body), Mask() });
        bool done = ad_loop(Mask::Backend, 1, 0, -1, name, payload.get(), read, write, cond_cb, body_cb, del, true);
        State out = std::move(payload->state);
        if (!done)
            payload.release(); // the AD graph owns it now
        return out;
    }

    // --- The sampling proxy (sampling.rs): Mitsuba's GGX with visible-normal
    // sampling, mixed with a cosine lobe.

    MicrofacetDistribution<Float, Spectrum> proxy() const {
        return MicrofacetDistribution<Float, Spectrum>(MicrofacetType::GGX, m_alpha, true);
    }

    Float proxy_pdf(const Vector3f &wi, const Vector3f &wo) const {
        Vector3f h = dr::normalize(wi + wo);
        // wi ≈ −wo: h is ill-defined and the Jacobian's cosine may round to ≤ 0.
        Float cos_oh = dr::dot(wo, h);
        Float ggx = dr::select(cos_oh > 0.f, proxy().pdf(wi, h) / (4.f * cos_oh), 0.f);
        Float cosine = warp::square_to_cosine_hemisphere_pdf(wo);
        return dr::select(wi.z() <= 0.f || wo.z() <= 0.f, 0.f, dr::lerp(ggx, cosine, m_cosine_weight));
    }

    Float sampling_pdf(const Vector3f &wi, const Vector3f &wo) const {
        return m_tabulated ? tab_pdf(wi, wo) : proxy_pdf(wi, wo);
    }

    // --- Tabulated sampling (tabulated.rs).

    struct Tabulated {
        Float vers_edges, marginal, conditional, density, cosine_weight;
        float margin = 0.f;
        uint32_t ni = 1, nh = 1, nphi = 1;
    };

    /// 1 − cos θ, exact near the normal: sin²θ / (1 + cos θ).
    /// (Kept off 0 by 1e-30: its square roots' derivatives are infinite there.)
    static Float vers_of(const Vector3f &v) {
        return dr::maximum((dr::square(v.x()) + dr::square(v.y())) / (1.f + v.z()), 1e-30f);
    }

    /// (cos, sin) of wi's azimuth, (1, 0) at the normal.
    static std::pair<Float, Float> azimuth(const Vector3f &wi) {
        Float r2 = dr::square(wi.x()) + dr::square(wi.y());
        Mask on = r2 > 0.f;
        Float inv = dr::rsqrt(dr::select(on, r2, 1.f));
        inv *= dr::fnmadd(0.5f * r2, dr::square(inv), 1.5f); // Newton: CUDA's rsqrt is good to 2 ulp only
        return { dr::select(on, wi.x() * inv, 1.f), dr::select(on, wi.y() * inv, 0.f) };
    }

    /// The lower slice around wi's θi and the upper one's weight.
    std::pair<UInt32, Float> tab_slices(const Vector3f &wi) const {
        float n = (float) m_tab.ni;
        Float t = dr::clip(dr::sqrt(vers_of(wi)) * n - 0.5f, 0.f, n - 1.f);
        Float lo = dr::minimum(dr::floor(t), n - 2.f);
        return { UInt32(lo), t - lo };
    }

    /// tabulated.rs `density_at`: the two slices' mixture in cell (k, j), slices innermost.
    Float tab_density(const UInt32 &lo, const Float &f, const UInt32 &k, const UInt32 &j, Mask active) const {
        UInt32 at = (k * m_tab.nphi + j) * m_tab.ni + lo;
        return dr::lerp(dr::gather<Float>(m_tab.density, at, active), dr::gather<Float>(m_tab.density, at + 1u, active), f);
    }

    /// tabulated.rs `mixture`: the pdf over ωo given the density d over h.
    Float tab_mixture(const Vector3f &wo, const Vector3f &h, const Float &d) const {
        Float cos_oh = dr::dot(wo, h);
        return dr::lerp(dr::select(cos_oh > 0.f, d / (4.f * cos_oh), 0.f), wo.z() * dr::InvPi<float>, m_tab.cosine_weight);
    }

    Float tab_pdf(const Vector3f &wi, const Vector3f &wo) const {
        const Tabulated &T = m_tab;
        Vector3f h = dr::normalize(wi + wo);
        Float g = dr::sqrt(dr::sqrt(vers_of(h))) * (float) T.nh;
        UInt32 k = UInt32(dr::minimum(dr::floor(g), (float) (T.nh - 1)));
        auto [c, s] = azimuth(wi);
        Float phi = dr::atan2(h.y() * c - h.x() * s, h.x() * c + h.y() * s);
        Float gj = (phi + dr::Pi<float>) * ((float) T.nphi / (2.f * dr::Pi<float>));
        UInt32 j = UInt32(dr::clip(dr::floor(gj), 0.f, (float) (T.nphi - 1)));
        auto [lo, f] = tab_slices(wi);
        // A NaN bin would gather anywhere: such lanes are masked (their pdf is 0).
        Mask valid = wi.z() > 0.f && wo.z() > 0.f && dr::isfinite(g) && dr::isfinite(gj);
        return dr::select(valid, tab_mixture(wo, h, tab_density(lo, f, k, j, valid)), 0.f);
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

    /// tabulated.rs `remainder`: where u falls in its CDF step, kept a margin
    /// inside the cell so that the pdf of the sampled direction is its cell's.
    Float tab_remainder(const Float &cdf, const UInt32 &at, const Float &u, Mask active) const {
        Float lo = dr::gather<Float>(cdf, at, active), hi = dr::gather<Float>(cdf, at + 1u, active);
        float m = m_tab.margin;
        return dr::select(hi > lo, dr::clip((u - lo) / (hi - lo), m, 1.f - m), m);
    }

    /// tabulated.rs `sample`, past the cosine lobe's choice: the direction.
    Vector3f tab_sample(const Vector3f &wi, const Float &s1, const Point2f &s2, Mask active) const {
        const Tabulated &T = m_tab;
        auto [lo, f] = tab_slices(wi);
        UInt32 s = dr::select((s1 - T.cosine_weight) / (1.f - T.cosine_weight) < f, lo + 1u, lo);
        UInt32 m_off = s * (T.nh + 1);
        UInt32 k = tab_search(T.marginal, m_off, T.nh, s2.x(), active);
        UInt32 c_off = (s * T.nh + k) * (T.nphi + 1);
        UInt32 j = tab_search(T.conditional, c_off, T.nphi, s2.y(), active);
        Float v0 = dr::gather<Float>(T.vers_edges, k, active), v1 = dr::gather<Float>(T.vers_edges, k + 1u, active);
        Float v = dr::fmadd(tab_remainder(T.marginal, m_off + k, s2.x(), active), v1 - v0, v0);
        Float cos_t = 1.f - v, sin_t = dr::sqrt(dr::maximum(v * (2.f - v), 0.f));
        Float phi = (Float(j) + tab_remainder(T.conditional, c_off + j, s2.y(), active)) *
                        (2.f * dr::Pi<float> / (float) T.nphi) - dr::Pi<float>;
        auto [sp, cp] = dr::sincos(phi);
        auto [c, sn] = azimuth(wi);
        Float x = sin_t * cp, y = sin_t * sp;
        Vector3f h(x * c - y * sn, x * sn + y * c, cos_t);
        return reflect(wi, h);
    }

    /// The mirror direction of wi about m.
    static Vector3f reflect(const Vector3f &wi, const Vector3f &m) { return dr::fmsub(m, 2.f * dr::dot(wi, m), wi); }

    /// The device copies of this variant's tables, by the view's identity,
    /// length, precision and whether it carries band weights (pbrdf.h), with
    /// their users. Never destroyed: they must not outlive Dr.Jit at exit.
    using Key = std::tuple<uint64_t, size_t, uint32_t, bool>;
    struct Device {
        TensorXf data;
        Half half;
        size_t users = 0;
    };
    static std::map<Key, Device> &devices() {
        static auto *m = new std::map<Key, Device>();
        return *m;
    }
    static std::mutex &devices_mutex() {
        static auto *m = new std::mutex();
        return *m;
    }
    Key m_key;
    bool m_shared = false;

    Axis m_axes[4];
    uint32_t m_degenerate_samples = 16;
    UInt32 m_strides[4];
    Half m_half;
    Float m_band_weights, m_wavelength, m_alpha, m_cosine_weight;
    Tabulated m_tab;
    bool m_tabulated = false;
    bool m_fixed_wavelength = false;
    bool m_integrated = false;
};

NAMESPACE_END(mitsuba)

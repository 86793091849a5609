#include <mitsuba/core/fresolver.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/render/bsdf.h>
#include <drjit-core/jit.h>

#include <pbrdf.h>

#include "jit_lookup.h"

#include <algorithm>
#include <memory>
#include <mutex>
#include <unordered_set>
#include <vector>

NAMESPACE_BEGIN(mitsuba)

/**!

.. _bsdf-pbrdf:

Measured polarimetric BRDF (:monosp:`pbrdf`)
--------------------------------------------

.. pluginparameters::

 * - filename
   - |string|
   - A pBRDF table in the KAIST dataset's format (Mitsuba TensorFile ``.pbsdf``).
 * - sampling
   - |string|
   - ``"proxy"``: importance-sample the Lambert + GGX proxy of the built-in
     (``alpha_sample``); ``"tabulated"``: sample distributions tabulated from
     the table itself, conditioned on the incident angle, built on first use
     and shared by the BSDFs on one file (Default: ``"proxy"``).
 * - alpha_sample
   - |float| or |string|
   - GGX roughness of the importance-sampling proxy, or ``"auto"`` to fit the
     proxy's roughness and lobe weight to the table's intensity at load time
     (logged) (Default: 0.1, the built-in's proxy). Only with
     ``sampling="proxy"``.
 * - wavelength
   - |float|
   - Render only this wavelength in nm (360-830) in every channel; outside
     the table's bands the nearest band is used, with a warning (Default:
     all wavelengths). Only the bands it lies between are kept in memory.
 * - jit_path
   - |string|
   - JIT variants: ``"symbolic"`` evaluates the table in Dr.Jit operations
     that fuse into Mitsuba's kernels (the table is uploaded once);
     ``"batch"`` copies each call's inputs to the host and evaluates them in
     the Rust core, which needs evaluated loops and calls (Default:
     ``"symbolic"``).
 * - precision
   - |string|
   - ``"single"`` or ``"half"``: hold the table as 32- or 16-bit floats
     (half: half the memory, relative error <= 2^-11 per entry) (Default:
     ``"single"``).

Drop-in replacement for :ref:`measured_polarized <bsdf-measured_polarized>`
(Baek et al. 2020, "Image-Based Acquisition and Modeling of Polarimetric
Reflectance"), with the same conventions, implemented by a Rust core. This
file only marshals data in and out of it.

- Polarized variants return the 4x4 Mueller matrix on Mitsuba's Stokes bases;
  unpolarized variants return its intensity M00.
- Spectral variants interpolate the measured bands linearly in wavelength,
  clamped outside their range. RGB variants integrate the interpolated band
  spectrum against the CIE 1931 2-degree colour matching functions under D65
  and convert XYZ to linear sRGB (a flat reflectance of 1 gives white);
  monochrome variants use luminance Y. No fixed ``wavelength`` is needed.
- Tables without grid fields use the implicit KAIST grid, with a warning
  (each distinct warning is logged once per process).
- Memory: a polarized single-precision table is read from the file as
  lookups first reach each part of it (loading reads only the header and
  grids), and each part is checked for infinite entries when read. If the
  file is truncated or rewritten while the BSDF holds it, the first query
  needing a part not yet read ends the render with an error naming the file
  ("changed on disk since it was loaded"); parts read before keep their
  loaded values, and a file replaced by renaming keeps being read as loaded. Unpolarized variants keep only M00
  (16x less memory); conversions run once, in parallel, and are logged. BSDFs
  sharing a file and a layout share one table (in JIT variants, one device
  copy, until one is assigned its own ``data``).
- Sampling (proxy): with probability 0.1 a cosine-weighted direction,
  otherwise a GGX visible-normal reflection with roughness ``alpha_sample``;
  with ``"auto"`` the roughness and the cosine lobe's probability are fitted
  to the table.
- Sampling (tabulated): with probability 0.05 a cosine-weighted direction,
  otherwise a half vector drawn from a piecewise-constant distribution over
  (θh, φh) tabulated from the table's M00 and polarized energy at 32
  incident angles (2.0 MiB per table; built in one parallel pass over
  the table, logged on the symbolic path).
- JIT variants run the symbolic path by default: the lookup in Dr.Jit
  operations in the variant's float32, fused into Mitsuba's kernels, held in
  the tests to a float64 reference within float32 error. Gradients flow
  through it with respect to the directions (geometry, lights) and, in AD
  variants, the table entries: ``data`` (``mi.traverse``) is the table as
  held, a tensor of shape [φd, θd, θh, bands, 16] (RGB and mono variants:
  the bands integrated into the channels; unpolarized variants: M00 alone,
  1 entry); assigning it keeps the shape and does not recompile. Assigned
  values must be finite and within ±1e30 (``update()`` refuses others,
  naming the file); an interpolated M00 below zero renders as 0 with its
  gradient passed straight through the clamp (an entry an optimizer pushed
  negative still learns), except where RGB and mono hold colour channels,
  which a colour outside the gamut makes negative. Not
  differentiable: the grids, half-precision tables (``data`` is not exposed),
  the scalar variants and the batch path; a change of ``data`` leaves the
  sampling distributions as they were (still valid, maybe less efficient).
  With ``jit_path="batch"`` they evaluate on the host and
  require evaluated loops and calls: render with ``pbrdf_mitsuba.render()`` or
  switch off ``dr.JitFlag.SymbolicLoops`` and ``dr.JitFlag.SymbolicCalls``;
  no gradient can flow there, so inputs that carry one are an error.
- ``alpha_sample`` is a scene parameter (``mi.traverse``; with ``"auto"`` it
  holds the fitted value, next to the read-only ``cosine_weight``); changing
  it does not recompile kernels. With ``sampling="tabulated"`` neither is
  exposed (they would have no effect).

.. code-block:: xml

    <bsdf type="pbrdf">
        <string name="filename" value="gold.pbsdf"/>
        <float name="alpha_sample" value="0.02"/>
    </bsdf>
*/
template <typename Float, typename Spectrum>
class Pbrdf final : public BSDF<Float, Spectrum> {
public:
    MI_IMPORT_BASE(BSDF, m_flags, m_components)
    MI_IMPORT_TYPES()

    Pbrdf(const Properties &props) : Base(props) {
        m_flags = BSDFFlags::GlossyReflection | BSDFFlags::FrontSide;
        m_components.push_back(m_flags);

        if (pbrdf_abi_version() != PBRDF_ABI_VERSION)
            Throw("pbrdf: the Rust core has C ABI version %u, this plugin was built for %u: reinstall the package",
                  pbrdf_abi_version(), PBRDF_ABI_VERSION);
        m_filename = file_resolver()->resolve(props.get<std::string_view>("filename")).string();
        PbrdfOptions opts = pbrdf_options_default();
        std::string_view sampling = props.get<std::string_view>("sampling", "proxy");
        if (sampling != "proxy" && sampling != "tabulated")
            Throw("pbrdf: sampling must be \"proxy\" or \"tabulated\", got \"%s\"", sampling);
        opts.sampling = sampling == "tabulated" ? PBRDF_SAMPLING_TABULATED : PBRDF_SAMPLING_PROXY;
        if (opts.sampling == PBRDF_SAMPLING_TABULATED && props.has_property("alpha_sample"))
            Throw("pbrdf: alpha_sample sets the proxy's roughness and has no effect with sampling=\"tabulated\"");
        if (props.has_property("alpha_sample") &&
            props.type("alpha_sample") == Properties::Type::String) {
            if (props.get<std::string_view>("alpha_sample") != "auto")
                Throw("pbrdf: alpha_sample must be a number or \"auto\"");
            opts.alpha_sample = 0.f; // the core's "fit the proxy"
        } else {
            opts.alpha_sample = props.get<ScalarFloat>("alpha_sample", 0.1f);
            if (!(opts.alpha_sample > 0.f))
                Throw("pbrdf: alpha_sample must be positive or \"auto\", got %f", opts.alpha_sample);
        }
        if (props.has_property("wavelength")) { // the core checks the range
            opts.wavelength = props.get<ScalarFloat>("wavelength");
            opts.fixed_wavelength = true;
        }
        std::string_view precision = props.get<std::string_view>("precision", "single");
        if (precision != "single" && precision != "half")
            Throw("pbrdf: precision must be \"single\" or \"half\", got \"%s\"", precision);
        opts.precision = precision == "half" ? PBRDF_PRECISION_HALF : PBRDF_PRECISION_SINGLE;
        std::string_view jit_path = props.get<std::string_view>("jit_path", "symbolic");
        if (jit_path != "symbolic" && jit_path != "batch")
            Throw("pbrdf: jit_path must be \"symbolic\" or \"batch\", got \"%s\"", jit_path);
        opts.polarized = is_polarized_v<Spectrum>;
        opts.color = is_spectral_v<Spectrum> ? PBRDF_COLOR_SPECTRAL
                     : is_rgb_v<Spectrum>    ? PBRDF_COLOR_RGB
                                             : PBRDF_COLOR_MONO;
        PbrdfBsdf *handle = nullptr;
        if (pbrdf_bsdf_new(m_filename.c_str(), &opts, &handle) != PBRDF_RESULT_OK)
            Throw("%s", last_error());
        m_handle.reset(handle); // freed however the constructor ends
        for (size_t i = 0; i < pbrdf_bsdf_warning_count(m_handle.get()); ++i)
            warn_once(m_filename + ": " + pbrdf_bsdf_warning(m_handle.get(), i));
        check(pbrdf_bsdf_info(m_handle.get(), &m_info), "info");
        if (m_info.values_per_query != Channels * (is_polarized_v<Spectrum> ? 16 : 1))
            Throw("pbrdf: the core returns %zu values per query for this variant",
                  m_info.values_per_query);
        if (m_info.convert_seconds >= 0.0)
            Log(Info, "%s: held as %s%s, %zu of %zu bands: %.1f MiB (converted in %.2f s)",
                m_filename, m_info.entries_held == 1 ? "M00 only, " : "",
                m_info.precision == PBRDF_PRECISION_HALF ? "half" : "single", m_info.bands_held,
                m_info.shape[3], m_info.table_bytes / 1048576.0, m_info.convert_seconds);
        if (opts.alpha_sample == 0.f)
            Log(Info, "%s: fitted sampling proxy: alpha_sample = %.4f, cosine lobe weight = %.3f",
                m_filename, m_info.alpha_sample, m_info.cosine_weight);
        m_alpha_sample = m_info.alpha_sample;
        if constexpr (dr::is_jit_v<Float>) {
            if (jit_path == "symbolic") {
                PbrdfTableView view;
                check(pbrdf_bsdf_table(m_handle.get(), &view), "table");
                m_jit = std::make_unique<Jit>(view, m_info.alpha_sample, m_info.cosine_weight,
                                              opts.fixed_wavelength ? opts.wavelength : -1.f);
                check(pbrdf_bsdf_release_table(m_handle.get()), "release_table"); // the JIT backend holds a copy
                for (size_t k = 0; k < 5 && m_jit->data.size(); ++k)
                    m_data_shape[k] = m_jit->data.shape(k);
                if (opts.sampling == PBRDF_SAMPLING_TABULATED) {
                    PbrdfTabulatedView tab;
                    check(pbrdf_bsdf_tabulated(m_handle.get(), &tab), "tabulated");
                    m_jit->set_tabulated(tab);
                    check(pbrdf_bsdf_info(m_handle.get(), &m_info), "info");
                    Log(Info, "%s: tabulated sampling distributions: %.2f MiB, built in %.2f s", m_filename,
                        m_info.tabulated_bytes / 1048576.0, m_info.tabulated_seconds);
                }
            }
        }
    }

    void traverse(TraversalCallback *cb) override {
        if constexpr (dr::is_jit_v<Float>) {
            if (m_jit && m_data_shape[0])
                cb->put("data", m_jit->data, +ParamFlags::Differentiable);
        }
        if (m_info.sampling == PBRDF_SAMPLING_TABULATED)
            return; // the proxy's parameters would have no effect
        cb->put("alpha_sample", m_alpha_sample, ParamFlags::NonDifferentiable);
        // The proxy's cosine-lobe probability (fitted with "auto"), for inspection.
        cb->put("cosine_weight", m_info.cosine_weight, ParamFlags::NonDifferentiable | ParamFlags::ReadOnly);
    }

    void parameters_changed(const std::vector<std::string> &keys) override {
        if constexpr (dr::is_jit_v<Float>) {
            // m_data_shape is set where `data` is exposed (single precision): an assignment, even of an
            // empty tensor, is checked, and while one is refused the BSDF does not render.
            if (m_jit && m_data_shape[0] && (keys.empty() || std::find(keys.begin(), keys.end(), "data") != keys.end())) {
                m_jit->unshare(); // assigned: this BSDF's own table from now on
                const auto &shape = m_jit->data.shape();
                m_refused = shape.size() != 5 || !std::equal(shape.begin(), shape.end(), m_data_shape);
                if (m_refused)
                    Throw("pbrdf: %s: \"data\" must keep the table's shape [%zu, %zu, %zu, %zu, %zu]", m_filename,
                          m_data_shape[0], m_data_shape[1], m_data_shape[2], m_data_shape[3], m_data_shape[4]);
                dr::make_opaque(m_jit->data); // a kernel input, not a recorded expression
                // Assigned values are never rendered odd: a NaN (a file's hole) would zero or poison
                // the cells around it, and a file's reader refuses the rest.
                auto v = dr::detach(m_jit->data.array());
                auto odd = !dr::isfinite(v) || dr::abs(v) > 1e30f;
                m_refused = dr::any(odd); // and not rendered until good values are assigned
                if (m_refused)
                    Throw("pbrdf: %s: \"data\" was assigned %u values that are NaN, infinite or beyond ±1e30: "
                          "refused (a table with holes is filled before it is trained: pbrdf-table fill)", m_filename,
                          (unsigned) dr::count(odd).entry(0));
            }
        }
        if (!(m_alpha_sample > 0.f))
            Throw("pbrdf: alpha_sample must be positive, got %f", m_alpha_sample);
        check(pbrdf_bsdf_set_sampling(m_handle.get(), m_alpha_sample, m_info.cosine_weight), "set_sampling");
        m_info.alpha_sample = m_alpha_sample;
        if (m_jit)
            m_jit->set_sampling(m_alpha_sample, m_info.cosine_weight);
    }

    std::pair<BSDFSample3f, Spectrum> sample(const BSDFContext &ctx, const SurfaceInteraction3f &si,
                                             Float sample1, const Point2f &sample2,
                                             Mask active) const override {
        MI_MASKED_FUNCTION(ProfilerPhase::BSDFSample, active);
        BSDFSample3f bs = dr::zeros<BSDFSample3f>();
        if (!ctx.is_enabled(BSDFFlags::GlossyReflection))
            return { bs, 0.f };
        bs.sampled_component = 0;
        bs.sampled_type = +BSDFFlags::GlossyReflection;
        bs.eta = 1.f;
        Spectrum weight(0.f);

        if constexpr (!dr::is_jit_v<Float>) {
            if (!active)
                return { bs, 0.f };
            float wi[3] = { si.wi.x(), si.wi.y(), si.wi.z() }, s2[2] = { sample2.x(), sample2.y() },
                  wl[4], wo[3], out[64];
            wavelengths(si, wl);
            check(pbrdf_sample(m_handle.get(), wi, sample1, s2, wl, mode(ctx), wo, &bs.pdf, out), "sample");
            bs.wo = Vector3f(wo[0], wo[1], wo[2]);
            weight = unpack([&](size_t k) { return out[k]; });
        } else if (m_jit) {
            auto r = jit().sample(si.wi, sample1, sample2, jit_wavelengths(si), ctx.mode == TransportMode::Radiance, active);
            bs.wo = r.wo;
            bs.pdf = r.pdf;
            weight = from_mats(r.weight);
        } else {
            Batch b(si.wi, sample1, sample2, si, active);
            PbrdfBatch q = b.query();
            size_t n = b.n;
            std::vector<float> wo(3 * n), pdf(n), out(m_info.values_per_query * n);
            check(pbrdf_sample_batch(m_handle.get(), &q, mode(ctx), wo.data(), pdf.data(), out.data()),
                  "sample_batch");
            bs.wo = Vector3f(load(wo, 0, n), load(wo, 1, n), load(wo, 2, n));
            bs.pdf = load(pdf, 0, n);
            weight = unpack([&](size_t k) { return load(out, k, n); });
        }
        return { bs, weight };
    }

    Spectrum eval(const BSDFContext &ctx, const SurfaceInteraction3f &si, const Vector3f &wo,
                  Mask active) const override {
        MI_MASKED_FUNCTION(ProfilerPhase::BSDFEvaluate, active);
        if (!ctx.is_enabled(BSDFFlags::GlossyReflection))
            return 0.f;
        if constexpr (!dr::is_jit_v<Float>) {
            if (!active)
                return 0.f;
            float wi_[3] = { si.wi.x(), si.wi.y(), si.wi.z() }, wo_[3] = { wo.x(), wo.y(), wo.z() },
                  wl[4], out[64];
            wavelengths(si, wl);
            check(pbrdf_eval(m_handle.get(), wi_, wo_, wl, mode(ctx), out), "eval");
            return unpack([&](size_t k) { return out[k]; });
        } else if (m_jit) {
            return from_mats(jit().eval(si.wi, wo, jit_wavelengths(si), ctx.mode == TransportMode::Radiance, active));
        } else {
            Batch b(si.wi, wo, si, active);
            PbrdfBatch q = b.query();
            std::vector<float> out(m_info.values_per_query * b.n);
            check(pbrdf_eval_batch(m_handle.get(), &q, mode(ctx), out.data()), "eval_batch");
            return unpack([&](size_t k) { return load(out, k, b.n); });
        }
    }

    Float pdf(const BSDFContext &ctx, const SurfaceInteraction3f &si, const Vector3f &wo,
              Mask active) const override {
        MI_MASKED_FUNCTION(ProfilerPhase::BSDFEvaluate, active);
        if (!ctx.is_enabled(BSDFFlags::GlossyReflection))
            return 0.f;
        if constexpr (!dr::is_jit_v<Float>) {
            if (!active)
                return 0.f;
            float wi_[3] = { si.wi.x(), si.wi.y(), si.wi.z() }, wo_[3] = { wo.x(), wo.y(), wo.z() }, p;
            check(pbrdf_pdf(m_handle.get(), wi_, wo_, &p), "pdf");
            return p;
        } else if (m_jit) {
            return jit().pdf(si.wi, wo, active);
        } else {
            Batch b(si.wi, wo, si, active);
            PbrdfBatch q = b.query();
            std::vector<float> out(b.n);
            check(pbrdf_pdf_batch(m_handle.get(), &q, out.data()), "pdf_batch");
            return load(out, 0, b.n);
        }
    }

    /// Both at once: what MIS asks for. On the batch path one transfer of the
    /// inputs to the host serves both core calls.
    std::pair<Spectrum, Float> eval_pdf(const BSDFContext &ctx, const SurfaceInteraction3f &si,
                                        const Vector3f &wo, Mask active) const override {
        MI_MASKED_FUNCTION(ProfilerPhase::BSDFEvaluate, active);
        if (!ctx.is_enabled(BSDFFlags::GlossyReflection))
            return { 0.f, 0.f };
        if constexpr (!dr::is_jit_v<Float>) {
            return { eval(ctx, si, wo, active), pdf(ctx, si, wo, active) };
        } else if (m_jit) {
            return { from_mats(jit().eval(si.wi, wo, jit_wavelengths(si), ctx.mode == TransportMode::Radiance, active)),
                     jit().pdf(si.wi, wo, active) };
        } else {
            Batch b(si.wi, wo, si, active);
            PbrdfBatch q = b.query();
            std::vector<float> out(m_info.values_per_query * b.n), p(b.n);
            check(pbrdf_eval_batch(m_handle.get(), &q, mode(ctx), out.data()), "eval_batch");
            check(pbrdf_pdf_batch(m_handle.get(), &q, p.data()), "pdf_batch");
            return { unpack([&](size_t k) { return load(out, k, b.n); }), load(p, 0, b.n) };
        }
    }

    std::string to_string() const override {
        std::ostringstream oss;
        oss << "Pbrdf[" << std::endl
            << "  filename = \"" << m_filename << "\"," << std::endl
            << "  shape = [" << m_info.shape[0] << ", " << m_info.shape[1] << ", " << m_info.shape[2]
            << ", " << m_info.shape[3] << "]," << std::endl
            << "  sampling = " << (m_info.sampling == PBRDF_SAMPLING_TABULATED ? "tabulated" : "proxy") << "," << std::endl;
        if (m_info.sampling != PBRDF_SAMPLING_TABULATED)
            oss << "  alpha_sample = " << m_info.alpha_sample << "," << std::endl
                << "  cosine_weight = " << m_info.cosine_weight << "," << std::endl;
        oss
            << "  jit_path = " << (dr::is_jit_v<Float> ? (m_jit ? "symbolic" : "batch") : "none (scalar)") << std::endl
            << "]";
        return oss.str();
    }

    MI_DECLARE_CLASS(Pbrdf)

private:
    static constexpr size_t Channels = dr::size_v<UnpolarizedSpectrum>;
    using Jit = PbrdfJit<Float, Spectrum>;

    /// The symbolic lookup; refused while the last `data` assigned is.
    const Jit &jit() const {
        if (m_refused)
            Throw("pbrdf: %s: \"data\" holds values update() refused: assign finite ones of the table's shape",
                  m_filename);
        return *m_jit;
    }

    static wavelength_t<Spectrum> jit_wavelengths(const SurfaceInteraction3f &si) {
        if constexpr (is_spectral_v<Spectrum>)
            return si.wavelengths;
        else
            return {};
    }

    static Spectrum from_mats(const typename Jit::Mats &m) {
        return unpack([&](size_t k) { return m[k % Channels][k / Channels]; });
    }

    static uint32_t mode(const BSDFContext &ctx) {
        return ctx.mode == TransportMode::Radiance ? PBRDF_MODE_RADIANCE : PBRDF_MODE_IMPORTANCE;
    }

    /// Logs each distinct warning once per process (scenes are reloaded often).
    static void warn_once(const std::string &line) {
        static std::mutex mutex;
        static std::unordered_set<std::string> seen;
        std::lock_guard<std::mutex> guard(mutex);
        if (seen.insert(line).second)
            Log(Warn, "%s", line);
    }

    static std::string last_error() {
        char msg[2048];
        pbrdf_last_error(msg, sizeof(msg));
        return msg;
    }

    /// Throws the core's message (naming the file and the problem) on failure.
    void check(PbrdfResult r, const char *what) const {
        if (r != PBRDF_RESULT_OK)
            Throw("pbrdf: %s (in %s)", last_error(), what);
    }

    static void wavelengths(const SurfaceInteraction3f &si, float *wl) {
        for (size_t k = 0; k < 4; ++k)
            wl[k] = 0.f;
        if constexpr (is_spectral_v<Spectrum>)
            for (size_t k = 0; k < Channels; ++k)
                wl[k] = si.wavelengths[k];
    }

    /// Assembles a Spectrum from the core's values, value k being
    /// `entry * Channels + channel` (entry = row * 4 + column).
    template <typename Get> static Spectrum unpack(Get get) {
        Spectrum value(0.f);
        if constexpr (is_polarized_v<Spectrum>) {
            for (size_t i = 0; i < 4; ++i)
                for (size_t j = 0; j < 4; ++j)
                    for (size_t c = 0; c < Channels; ++c)
                        value(i, j)[c] = get((i * 4 + j) * Channels + c);
        } else {
            for (size_t c = 0; c < Channels; ++c)
                value[c] = get(c);
        }
        return value;
    }

    static Float load(const std::vector<float> &v, size_t k, size_t n) {
        return dr::load<Float>(v.data() + k * n, n);
    }

    /// JIT arrays of one call, evaluated and copied to the host (host
    /// code can only see evaluated arrays, so symbolic recording is refused).
    struct Batch {
        using Bool = dr::mask_t<Float>;
        size_t n = 1;
        bool sampling = false;
        std::vector<float> cols[10];
        std::vector<uint8_t> mask;

        Batch(const Vector3f &wi, const Vector3f &wo, const SurfaceInteraction3f &si, Mask active) {
            init({ &wi.x(), &wi.y(), &wi.z(), &wo.x(), &wo.y(), &wo.z() }, si, active);
        }
        Batch(const Vector3f &wi, const Float &s1, const Point2f &s2, const SurfaceInteraction3f &si,
              Mask active) {
            sampling = true;
            init({ &wi.x(), &wi.y(), &wi.z(), &s1, &s2.x(), &s2.y() }, si, active);
        }

        void init(std::initializer_list<const Float *> in, const SurfaceInteraction3f &si, Mask active) {
            if (jit_flag(JitFlag::SymbolicScope))
                Throw("pbrdf: the JIT variants evaluate the table on the host (jit_path=\"batch\") "
                      "and cannot be recorded symbolically. Render with pbrdf_mitsuba.render(scene, ...), "
                      "or set dr.set_flag(dr.JitFlag.SymbolicLoops, False) and "
                      "dr.set_flag(dr.JitFlag.SymbolicCalls, False) before rendering. (Dr.Jit traces "
                      "every BSDF alive in the process: a batch-path BSDF of another scene counts too.)");
            if constexpr (dr::is_diff_v<Float>) {
                bool grad = false;
                for (const Float *f : in)
                    grad |= dr::grad_enabled(*f);
                if (grad)
                    Throw("pbrdf: jit_path=\"batch\" evaluates the table on the host, where no gradient can "
                          "flow: differentiate with jit_path=\"symbolic\" (the default)");
            }
            std::vector<Float> arrays(in.size());
            size_t i = 0;
            for (const Float *f : in)
                arrays[i++] = *f;
            if constexpr (is_spectral_v<Spectrum>)
                for (size_t k = 0; k < Channels; ++k)
                    arrays.push_back(si.wavelengths[k]);
            for (const Float &a : arrays)
                n = std::max(n, dr::width(a));
            n = std::max(n, dr::width(active));
            Bool act = active;
            for (Float &a : arrays)
                if (dr::width(a) != n)
                    a = a + dr::zeros<Float>(n);
            if (dr::width(act) != n)
                act = act && dr::full<Bool>(true, n);
            for (Float &a : arrays)
                dr::schedule(a);
            dr::schedule(act);
            dr::eval();
            for (size_t k = 0; k < arrays.size(); ++k) {
                cols[k].resize(n);
                jit_memcpy(dr::backend_v<Float>, cols[k].data(), arrays[k].data(), n * sizeof(float));
            }
            mask.resize(n);
            jit_memcpy(dr::backend_v<Float>, mask.data(), act.data(), n);
        }

        PbrdfBatch query() const {
            PbrdfBatch q{};
            q.n = n;
            // Columns: wi, then wo (eval, pdf) or sample1, sample2 (sample), then wavelengths.
            for (size_t k = 0; k < 3; ++k) {
                q.wi[k] = cols[k].data();
                if (!sampling)
                    q.wo[k] = cols[3 + k].data();
            }
            if (sampling) {
                q.sample1 = cols[3].data();
                q.sample2[0] = cols[4].data();
                q.sample2[1] = cols[5].data();
            }
            if constexpr (is_spectral_v<Spectrum>)
                for (size_t k = 0; k < Channels; ++k)
                    q.wavelengths[k] = cols[6 + k].data();
            q.active = mask.data();
            return q;
        }
    };

    std::string m_filename;
    struct HandleFree {
        void operator()(PbrdfBsdf *h) const { pbrdf_bsdf_free(h); }
    };
    std::unique_ptr<PbrdfBsdf, HandleFree> m_handle;
    PbrdfInfo m_info{};
    ScalarFloat m_alpha_sample;
    std::unique_ptr<Jit> m_jit;
    bool m_refused = false; // the last `data` assigned was refused
    size_t m_data_shape[5] = {};
};

MI_EXPORT_PLUGIN(Pbrdf)
NAMESPACE_END(mitsuba)

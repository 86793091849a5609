// Drives BSDF plugins through Mitsuba's C++ interface in scalar variants, so
// that neither Python nor the JIT is what is measured:
//
//   pbrdf_harness bench  VARIANT PLUGIN_DIR TYPE FILENAME N [ALPHA]
//       single-thread eval, pdf and sample calls per second on N random
//       direction pairs (best of 3 passes); prints one JSON object.
//   pbrdf_harness stress VARIANT PLUGIN_DIR TYPE FILENAME QUERIES OUT
//       runs eval, pdf and sample on every query of the binary file QUERIES
//       (uint64 n, then float32 wi[3][n], wo[3][n], sample1[n], sample2[2][n],
//       wavelengths[4][n]) and writes float32 [5][n] to OUT: sum |eval|, pdf,
//       sampled pdf, sum |sample weight|, |sampled wo| (sums propagate any
//       non-finite value).
//
// VARIANT is scalar_spectral_polarized or scalar_rgb; PLUGIN_DIR lists the
// folders holding plugins/ (e.g. pbrdf_mitsuba's and mitsuba's), ':'-separated.

#include <mitsuba/core/fresolver.h>
#include <mitsuba/core/logger.h>
#include <mitsuba/core/plugin.h>
#include <mitsuba/core/properties.h>
#include <mitsuba/core/thread.h>
#include <mitsuba/render/bsdf.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <random>
#include <string>
#include <vector>

using namespace mitsuba;

namespace {

struct Queries {
    size_t n = 0;
    std::vector<float> v; // wi 3n, wo 3n, s1 n, s2 2n, wl 4n
    const float *col(size_t k) const { return v.data() + k * n; }
};

Queries read_queries(const std::string &path) {
    std::ifstream f(path, std::ios::binary);
    uint64_t n = 0;
    if (!f.read(reinterpret_cast<char *>(&n), 8))
        throw std::runtime_error(path + ": cannot read the query count");
    Queries q;
    q.n = n;
    q.v.resize(13 * n);
    if (!f.read(reinterpret_cast<char *>(q.v.data()), q.v.size() * sizeof(float)))
        throw std::runtime_error(path + ": truncated query file");
    return q;
}

template <typename Spectrum> float abs_sum(const Spectrum &s) {
    float acc = 0.f;
    if constexpr (is_polarized_v<Spectrum>) {
        for (size_t i = 0; i < 4; ++i)
            for (size_t j = 0; j < 4; ++j)
                for (size_t c = 0; c < dr::size_v<decltype(s(i, j))>; ++c)
                    acc += std::abs(s(i, j)[c]);
    } else {
        for (size_t c = 0; c < dr::size_v<Spectrum>; ++c)
            acc += std::abs(s[c]);
    }
    return acc;
}

template <typename Float, typename Spectrum>
int run(const std::string &cmd, const std::string &variant, char **argv, int argc) {
    MI_IMPORT_TYPES(BSDF)
    Properties props(argv[4]);
    if (std::string(argv[5]) != "-") // "-": a plugin without a table (e.g. pplastic)
        props.set("filename", std::string(argv[5]));
    if (cmd == "bench" && argc > 7) {
        std::string alpha = argv[7];
        if (alpha == "auto")
            props.set("alpha_sample", alpha);
        else
            props.set("alpha_sample", (double) std::stof(alpha));
    }
    ref<BSDF> bsdf(static_cast<BSDF *>(
        PluginManager::instance()->create_object(props, variant, ObjectType::BSDF).get()));
    BSDFContext ctx;
    SurfaceInteraction3f si = dr::zeros<SurfaceInteraction3f>();
    if constexpr (is_spectral_v<Spectrum>)
        si.wavelengths = UnpolarizedSpectrum(450.f, 520.f, 580.f, 640.f);

    if (cmd == "bench") {
        size_t n = std::stoul(argv[6]);
        std::mt19937 rng(7);
        std::uniform_real_distribution<float> u(0.f, 1.f);
        auto hemi = [&] {
            float z = 0.02f + 0.98f * u(rng), p = 6.2831853f * u(rng), r = std::sqrt(1.f - z * z);
            return Vector3f(r * std::cos(p), r * std::sin(p), z);
        };
        std::vector<Vector3f> wi(n), wo(n);
        std::vector<float> s1(n), s2(2 * n);
        for (size_t i = 0; i < n; ++i) {
            wi[i] = hemi();
            wo[i] = hemi();
            s1[i] = u(rng);
            s2[2 * i] = u(rng);
            s2[2 * i + 1] = u(rng);
        }
        double sink = 0.0;
        // Best of 3 passes: the first also pays for faulting in the pages of
        // the rows of a table read on demand that the queries reach.
        auto time = [&](auto &&f) {
            double best = 0.0;
            for (int pass = 0; pass < 3; ++pass) {
                auto t0 = std::chrono::steady_clock::now();
                for (size_t i = 0; i < n; ++i)
                    f(i);
                double dt = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
                best = std::max(best, n / dt);
            }
            return best;
        };
        double eval = time([&](size_t i) {
            si.wi = wi[i];
            sink += abs_sum(bsdf->eval(ctx, si, wo[i]));
        });
        double pdf = time([&](size_t i) {
            si.wi = wi[i];
            sink += bsdf->pdf(ctx, si, wo[i]);
        });
        double sample = time([&](size_t i) {
            si.wi = wi[i];
            auto [bs, w] = bsdf->sample(ctx, si, s1[i], Point2f(s2[2 * i], s2[2 * i + 1]));
            sink += abs_sum(w) + bs.pdf;
        });
        std::printf("{\"eval_per_s\": %.1f, \"pdf_per_s\": %.1f, \"sample_per_s\": %.1f, \"checksum\": %g}\n",
                    eval, pdf, sample, sink);
        return 0;
    }

    Queries q = read_queries(argv[6]);
    size_t n = q.n;
    std::vector<float> out(5 * n);
    for (size_t i = 0; i < n; ++i) {
        si.wi = Vector3f(q.col(0)[i], q.col(1)[i], q.col(2)[i]);
        Vector3f wo(q.col(3)[i], q.col(4)[i], q.col(5)[i]);
        if constexpr (is_spectral_v<Spectrum>)
            si.wavelengths = UnpolarizedSpectrum(q.col(9)[i], q.col(10)[i], q.col(11)[i], q.col(12)[i]);
        out[i] = abs_sum(bsdf->eval(ctx, si, wo));
        out[n + i] = bsdf->pdf(ctx, si, wo);
        auto [bs, w] = bsdf->sample(ctx, si, q.col(6)[i], Point2f(q.col(7)[i], q.col(8)[i]));
        out[2 * n + i] = bs.pdf;
        out[3 * n + i] = abs_sum(w);
        out[4 * n + i] = dr::norm(bs.wo);
    }
    std::ofstream f(argv[7], std::ios::binary);
    f.write(reinterpret_cast<const char *>(out.data()), out.size() * sizeof(float));
    return f ? 0 : 1;
}

} // namespace

int main(int argc, char **argv) {
    std::string cmd = argc > 1 ? argv[1] : "";
    if (!((cmd == "bench" && argc >= 7) || (cmd == "stress" && argc == 8))) {
        std::fprintf(stderr, "usage: %s bench VARIANT PLUGIN_DIR TYPE FILENAME N [ALPHA]\n"
                             "       %s stress VARIANT PLUGIN_DIR TYPE FILENAME QUERIES OUT\n",
                     argv[0], argv[0]);
        return 2;
    }
    Thread::static_initialization();
    Logger::static_initialization();
    Thread::thread()->logger()->set_log_level(mitsuba::LogLevel::Warn);
    // PLUGIN_DIR: folders holding plugins/, separated by ':'.
    for (std::string dirs = argv[3]; !dirs.empty();) {
        size_t k = dirs.find(':');
        file_resolver()->append(dirs.substr(0, k));
        dirs = k == std::string::npos ? "" : dirs.substr(k + 1);
    }
    std::string variant = argv[2];
    try {
        if (variant == "scalar_spectral_polarized")
            return run<float, MuellerMatrix<Spectrum<float, 4>>>(cmd, variant, argv, argc);
        if (variant == "scalar_rgb")
            return run<float, Color<float, 3>>(cmd, variant, argv, argc);
        std::fprintf(stderr, "unsupported variant %s\n", variant.c_str());
        return 2;
    } catch (const std::exception &e) {
        std::fprintf(stderr, "%s\n", e.what());
        return 1;
    }
}

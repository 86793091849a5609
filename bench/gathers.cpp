// The gather limit of the JIT lookup's table layout: a Dr.Jit LLVM kernel
// that does only the symbolic lookup's packet gathers (every band of a
// node, 16 floats, at the 8 corners of each query's cell, with the same
// dr::gather of a 16-float packet the plugin issues) and sums them with the
// trilinear weights. Cells and weights come precomputed and evaluated, so
// what is timed is the memory access and nothing else.
//
//   pbrdf_gathers INPUT THREADS
//       THREADS: Dr.Jit's LLVM thread count (a Mitsuba process's, so that the
//       limit is measured with as many cores as the lookup).
//       INPUT: uint64 n, uint64 bands, uint64 size, float32 data[size],
//       uint32 node[8][n] (the corners' node indices), float32 weight[8][n].
//       Prints {"per_second": lanes/s (warm, best of 5), "first_call_s",
//       "gathers": packets per lane, "threads"}.

#include <drjit/array.h>
#include <drjit/jit.h>

#include <chrono>
#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

namespace dr = drjit;
using Float = dr::LLVMArray<float>;
using UInt32 = dr::LLVMArray<uint32_t>;
using Packet = dr::Array<Float, 16>;

int main(int argc, char **argv) {
    if (argc != 3) {
        std::fprintf(stderr, "usage: %s INPUT THREADS\n", argv[0]);
        return 2;
    }
    std::ifstream f(argv[1], std::ios::binary);
    uint64_t head[3];
    if (!f.read((char *) head, sizeof(head))) {
        std::fprintf(stderr, "%s: truncated header\n", argv[1]);
        return 1;
    }
    const uint64_t n = head[0], bands = head[1], size = head[2];
    std::vector<float> data(size), weight(8 * n);
    std::vector<uint32_t> node(8 * n);
    if (!f.read((char *) data.data(), size * 4) || !f.read((char *) node.data(), 8 * n * 4) ||
        !f.read((char *) weight.data(), 8 * n * 4)) {
        std::fprintf(stderr, "%s: truncated (n %llu, bands %llu, size %llu)\n", argv[1],
                     (unsigned long long) n, (unsigned long long) bands, (unsigned long long) size);
        return 1;
    }
    jit_set_log_level_stderr(LogLevel::Warn);
    jit_init(1u << (uint32_t) JitBackend::LLVM);
    if (!jit_has_backend(JitBackend::LLVM)) {
        std::fprintf(stderr, "Dr.Jit's LLVM backend is unavailable (no libLLVM found)\n");
        return 1;
    }
    jit_llvm_set_thread_count((uint32_t) std::stoul(argv[2]));
    double per_second, first;
    {
        Float table = dr::load<Float>(data.data(), size);
        UInt32 at[8];
        Float w[8];
        for (int c = 0; c < 8; ++c) {
            at[c] = dr::load<UInt32>(node.data() + c * n, n) * (uint32_t) bands;
            w[c] = dr::load<Float>(weight.data() + c * n, n);
        }
        dr::eval(table, at, w);
        auto kernel = [&] {
            Packet acc(0.f);
            for (int c = 0; c < 8; ++c)
                for (uint32_t b = 0; b < bands; ++b)
                    acc = dr::fmadd(dr::gather<Packet>(table, at[c] + b), w[c], acc);
            dr::eval(acc);
            jit_sync_thread();
        };
        auto seconds = [&] {
            auto t = std::chrono::steady_clock::now();
            kernel();
            return std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count();
        };
        first = seconds();
        double best = 1e30;
        for (int k = 0; k < 5; ++k)
            best = std::min(best, seconds());
        per_second = n / best;
    }
    uint32_t threads = jit_llvm_thread_count();
    jit_shutdown();
    std::printf("{\"per_second\": %.6g, \"first_call_s\": %.4g, \"gathers\": %llu, \"threads\": %u}\n", per_second,
                first, (unsigned long long) (8 * bands), threads);
    return 0;
}

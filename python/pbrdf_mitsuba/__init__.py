"""Measured polarimetric BRDFs (Baek et al. 2020) for Mitsuba 3.

Importing this package makes the ``pbrdf`` BSDF plugin visible to Mitsuba::

    import mitsuba as mi
    mi.set_variant('scalar_spectral_polarized')
    import pbrdf_mitsuba
    bsdf = mi.load_dict({'type': 'pbrdf', 'filename': 'gold.pbsdf'})

JIT variants evaluate the table in Dr.Jit kernels (``jit_path="symbolic"``,
the default) or on the host (``jit_path="batch"``, which needs symbolic loops
and calls off: :func:`render` takes care of that).
"""

from __future__ import annotations

import glob
import importlib.metadata
import os

try:  # the version of rust/Cargo.toml, through the package metadata
    __version__ = importlib.metadata.version("pbrdf-mitsuba")
except importlib.metadata.PackageNotFoundError:  # not installed (a source checkout)
    __version__ = "unknown"

_HERE = os.path.dirname(os.path.abspath(__file__))


# Where Debian and Ubuntu's libllvm19 package puts libLLVM 19.
_LIBLLVM_PATTERNS = ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", "/usr/lib/llvm-19/lib/libLLVM-19.so",
                     "/usr/lib/*/libLLVM-19.so*", "/usr/lib/llvm-19/lib/libLLVM.so*")


def _find_libllvm(patterns=_LIBLLVM_PATTERNS) -> str | None:
    """The first existing file matching ``patterns`` (a link is followed; a
    dangling one does not count)."""
    for pattern in patterns:
        hits = [p for p in sorted(glob.glob(pattern)) if os.path.isfile(p)]
        if hits:
            return hits[0]
    return None


# Dr.Jit finds libLLVM through DRJIT_LIBLLVM_PATH or the loader's default
# name, and the LLVM variants of the Mitsuba 3.9 wheels crash with Debian's
# default LLVM 15: point it at Debian's libLLVM 19 where one is installed,
# never over a path the user set.
if "DRJIT_LIBLLVM_PATH" not in os.environ:
    _llvm = _find_libllvm()
    if _llvm:
        os.environ["DRJIT_LIBLLVM_PATH"] = _llvm


def plugin_dir() -> str:
    """The folder holding ``plugins/pbrdf.so`` (for ``mitsuba -a``)."""
    return _HERE


def library_path() -> str:
    """The Rust core as a shared library (for ctypes)."""
    return os.path.join(_HERE, "lib", "libpbrdf.so")


def harness_path() -> str:
    """The scalar C++ harness (bench/harness.cpp) that drives plugins through
    Mitsuba's C++ interface: benchmarks and the numerical stress suite."""
    return os.path.join(_HERE, "bin", "pbrdf_harness")


def _resolver_add(path: str, front: bool) -> None:
    import mitsuba as mi

    fr = mi.file_resolver()
    if any(os.path.abspath(str(p)) == path for p in fr):
        return
    fr.prepend(path) if front else fr.append(path)


def _builtin_loaded() -> bool:
    """Whether Mitsuba's own measured_polarized plugin is mapped in this process."""
    try:
        with open("/proc/self/maps") as f:
            return any(line.rstrip().endswith("/mitsuba/plugins/measured_polarized.so") for line in f)
    except OSError:
        return False


_replacing = False


def register(replace_builtin: bool = False) -> None:
    """Makes ``pbrdf`` resolvable (done on import). With ``replace_builtin``,
    the type name ``measured_polarized`` resolves to this plugin too, so that
    scenes written for the built-in run unchanged; this only works before the
    built-in was loaded in this process."""
    global _replacing
    _resolver_add(_HERE, front=False)
    if not replace_builtin or _replacing:
        return
    if _builtin_loaded():
        raise RuntimeError(
            "pbrdf_mitsuba.register(replace_builtin=True): Mitsuba's built-in measured_polarized "
            "plugin is already loaded in this process, so its name can no longer be redirected. "
            "Call register() before loading any scene that uses measured_polarized.")
    # A copy of the plugin installed under the built-in's name (nothing is written at run time).
    _resolver_add(os.path.join(_HERE, "replace"), front=True)
    _replacing = True


def set_variant(variant: str) -> None:
    """``mitsuba.set_variant`` with clear errors: an unknown variant lists the
    available ones; a CUDA variant without a GPU says that no CUDA device or
    driver was found (instead of Dr.Jit's "backend hasn't been initialized");
    an LLVM variant without libLLVM says which library is missing."""
    import drjit as dr
    import mitsuba as mi

    if variant not in mi.variants():
        raise ValueError(f"unknown variant {variant!r}; this Mitsuba has {', '.join(mi.variants())}")
    if variant.startswith("cuda") and not dr.has_backend(dr.JitBackend.CUDA):
        raise RuntimeError(f"variant {variant} needs an NVIDIA GPU: no CUDA device or driver was found "
                           "(use an llvm_ad_* or scalar_* variant on this machine)")
    if variant.startswith("llvm") and not dr.has_backend(dr.JitBackend.LLVM):
        raise RuntimeError(f"variant {variant} needs libLLVM (version 19 for these wheels; e.g. apt-get install "
                           "libllvm19), which was not found")
    mi.set_variant(variant)


def load_scene(path, **params):
    """``mitsuba.load_file`` that works in every variant: unpolarized
    variants cannot load the ``stokes`` integrator, so a top-level one is
    replaced by the integrator it wraps."""
    import mitsuba as mi

    path = os.fspath(path)
    if mi.is_polarized:
        return mi.load_file(path, **params)
    _resolver_add(os.path.dirname(os.path.abspath(path)), front=False)
    return mi.load_string(without_stokes(path), **params)


def without_stokes(scene_file) -> str:
    """The scene's XML with a top-level ``stokes`` integrator replaced by the
    integrator it wraps."""
    import xml.etree.ElementTree as ET

    root = ET.parse(scene_file).getroot()
    for i, el in enumerate(list(root)):
        if el.tag == "integrator" and el.get("type") == "stokes":
            inner = el.find("integrator")
            root.remove(el)
            if inner is not None:
                root.insert(i, inner)
    return ET.tostring(root, encoding="unicode")


def channel_names(scene) -> list[str]:
    """The names of the channels of the scene's film, in the order of a
    render's last axis: e.g. R, G, B, then S0.R … S3.B with the ``stokes``
    integrator (mono variants: Y, then S0.R … S3.B with Y in each)."""
    b = scene.sensors()[0].film().bitmap()
    return [b.struct_()[i].name for i in range(b.channel_count())]


def render(scene, *args, **kwargs):
    """``mitsuba.render`` that works for every configuration: JIT variants
    render symbolically (megakernels), except where a pbrdf BSDF uses
    ``jit_path="batch"``, which evaluates on the host and refuses to be
    traced. Dr.Jit traces every BSDF alive in the process, so a batch-path
    BSDF of another scene counts too. A symbolic render that fails with that
    refusal is re-run with symbolic loops and calls off; any other error (out
    of memory, a table changed on disk, an interrupt) is raised at once."""
    import drjit as dr
    import mitsuba as mi

    if not mi.variant().startswith(("llvm", "cuda")):
        return mi.render(scene, *args, **kwargs)
    try:
        return mi.render(scene, *args, **kwargs)
    except RuntimeError as e:
        chain = []
        while e is not None and len(chain) < 16:
            chain.append(str(e))
            e = e.__cause__ or e.__context__
        if not any(BATCH_REFUSAL in m for m in chain):
            raise
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, False), dr.scoped_set_flag(dr.JitFlag.SymbolicCalls, False):
        return mi.render(scene, *args, **kwargs)


#: The batch path's refusal to be traced (cpp_plugin/pbrdf.cpp).
BATCH_REFUSAL = 'jit_path="batch") and cannot be recorded symbolically'


register()


def _integrators() -> None:
    """``polarized_prb`` (integrator.py) in this variant and every later one."""
    import mitsuba as mi

    from . import integrator

    integrator.register()
    mi.detail.add_variant_callback(integrator.register)


_integrators()

from .trained import physical_parameters, physical_table, save_table  # noqa: E402, F401 (inverse rendering)

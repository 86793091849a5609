"""The Rust core's BSDF through its C ABI (ctypes), on numpy arrays: the
same lookup the plugin runs, without Mitsuba's light transport."""

from __future__ import annotations

import ctypes
import os

import numpy as np

from . import library_path

RADIANCE, IMPORTANCE = 0, 1


class _Options(ctypes.Structure):
    _fields_ = [("alpha_sample", ctypes.c_float), ("sampling", ctypes.c_uint32), ("wavelength", ctypes.c_float),
                ("fixed_wavelength", ctypes.c_uint8),
                ("polarized", ctypes.c_uint8),
                ("color", ctypes.c_uint32), ("precision", ctypes.c_uint32)]


class _Info(ctypes.Structure):
    _fields_ = [("shape", ctypes.c_size_t * 4), ("channels", ctypes.c_size_t), ("entries", ctypes.c_size_t),
                ("values_per_query", ctypes.c_size_t), ("read_on_demand", ctypes.c_bool), ("entries_held", ctypes.c_size_t),
                ("bands_held", ctypes.c_size_t), ("precision", ctypes.c_uint32), ("table_bytes", ctypes.c_size_t),
                ("convert_seconds", ctypes.c_double), ("alpha_sample", ctypes.c_float),
                ("cosine_weight", ctypes.c_float), ("sampling", ctypes.c_uint32), ("tabulated_bytes", ctypes.c_size_t),
                ("tabulated_seconds", ctypes.c_double)]


_FP = ctypes.POINTER(ctypes.c_float)


class _Batch(ctypes.Structure):
    _fields_ = [("n", ctypes.c_size_t), ("wi", _FP * 3), ("wo", _FP * 3), ("wavelengths", _FP * 4),
                ("sample1", _FP), ("sample2", _FP * 2), ("active", ctypes.POINTER(ctypes.c_uint8))]


class _Axis(ctypes.Structure):
    _fields_ = [("values", ctypes.POINTER(ctypes.c_double)), ("len", ctypes.c_size_t), ("spacing", ctypes.c_uint32),
                ("inv_step", ctypes.c_double)]


class _TableView(ctypes.Structure):
    _fields_ = [("axes", _Axis * 4), ("entries", ctypes.c_size_t), ("strides", ctypes.c_size_t * 4),
                ("data", ctypes.c_void_p), ("len", ctypes.c_size_t), ("precision", ctypes.c_uint32),
                ("band_weights", ctypes.POINTER(ctypes.c_double)), ("degenerate_samples", ctypes.c_size_t),
                ("identity", ctypes.c_uint64)]


class _TabulatedView(ctypes.Structure):
    _fields_ = [("n_theta_i", ctypes.c_size_t), ("n_theta_h", ctypes.c_size_t), ("n_phi", ctypes.c_size_t),
                ("vers_edges", ctypes.POINTER(ctypes.c_double)), ("marginal", _FP), ("conditional", _FP),
                ("density", _FP), ("cosine_weight", ctypes.c_float), ("margin", ctypes.c_double)]


class FillShape(ctypes.Structure):
    _fields_ = [("nodes", ctypes.c_size_t * 4), ("entries", ctypes.c_size_t), ("periodic_phi", ctypes.c_uint8)]


class FillReport(ctypes.Structure):
    _fields_ = [("missing", ctypes.c_size_t), ("filled", ctypes.c_size_t), ("unreachable", ctypes.c_size_t),
                ("iterations", ctypes.c_size_t), ("converged", ctypes.c_bool), ("last_update", ctypes.c_double),
                ("residual", ctypes.c_double)]


class FillProgress(ctypes.Structure):
    _fields_ = [("sweeps", ctypes.c_uint64), ("last_update", ctypes.c_double)]


class DesignInfo(ctypes.Structure):
    _fields_ = [("settings", ctypes.c_size_t), ("rank", ctypes.c_size_t), ("condition", ctypes.c_double),
                ("singular_values", ctypes.c_double * 16)]


#: Every struct passed across the C ABI, by its name in include/pbrdf.h
#: (python_tests/test_abi.py checks them against the compiled header).
STRUCTS = {"PbrdfOptions": _Options, "PbrdfInfo": _Info, "PbrdfBatch": _Batch, "PbrdfAxis": _Axis,
           "PbrdfTableView": _TableView, "PbrdfTabulatedView": _TabulatedView, "PbrdfFillShape": FillShape,
           "PbrdfFillReport": FillReport, "PbrdfFillProgress": FillProgress, "PbrdfDesignInfo": DesignInfo}

SPACINGS = ("uniform", "square", "irregular")
SAMPLINGS = ("proxy", "tabulated")
#: The versions of the core's two C interfaces these bindings are written for.
ABI_VERSION, TOOLS_ABI_VERSION = 6, 2
_lib = None


class CoreError(RuntimeError):
    """A failed call into the core; ``code`` is its PbrdfResult."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


def library():
    """The Rust core (ctypes), loaded once; its C ABI version is checked."""
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(library_path())
        for name, expect in (("pbrdf_abi_version", ABI_VERSION), ("pbrdf_tools_abi_version", TOOLS_ABI_VERSION)):
            getattr(lib, name).restype = ctypes.c_uint32
            if getattr(lib, name)() != expect:
                raise ImportError(f"{library_path()}: {name}() is {getattr(lib, name)()}, expected {expect}: "
                                  "reinstall pbrdf_mitsuba")
        lib.pbrdf_bsdf_live_count.restype = ctypes.c_size_t
        lib.pbrdf_last_error.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
        lib.pbrdf_last_error.restype = ctypes.c_size_t
        lib.pbrdf_result_description.argtypes = [ctypes.c_uint32]
        lib.pbrdf_result_description.restype = ctypes.c_char_p
        lib.pbrdf_options_default.restype = _Options
        lib.pbrdf_bsdf_new.argtypes = [ctypes.c_char_p, ctypes.POINTER(_Options), ctypes.POINTER(ctypes.c_void_p)]
        lib.pbrdf_bsdf_info.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Info)]
        lib.pbrdf_bsdf_free.argtypes = [ctypes.c_void_p]
        lib.pbrdf_bsdf_warning_count.argtypes = [ctypes.c_void_p]
        lib.pbrdf_bsdf_warning_count.restype = ctypes.c_size_t
        lib.pbrdf_bsdf_warning.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
        lib.pbrdf_bsdf_warning.restype = ctypes.c_char_p
        lib.pbrdf_bsdf_bands.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.POINTER(ctypes.c_double))]
        lib.pbrdf_bsdf_table.argtypes = [ctypes.c_void_p, ctypes.POINTER(_TableView)]
        lib.pbrdf_bsdf_release_table.argtypes = [ctypes.c_void_p]
        lib.pbrdf_bsdf_tabulated.argtypes = [ctypes.c_void_p, ctypes.POINTER(_TabulatedView)]
        lib.pbrdf_eval_batch.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Batch), ctypes.c_uint32, _FP]
        lib.pbrdf_pdf_batch.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Batch), _FP]
        lib.pbrdf_sample_batch.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Batch), ctypes.c_uint32, _FP, _FP, _FP]
        # The tools interface: the rig's solvers and the workbench's array calls.
        u8, d, n, p = ctypes.POINTER(ctypes.c_uint8), ctypes.c_double, ctypes.c_size_t, ctypes.c_void_p
        pd = ctypes.POINTER(d)
        lib.pbrdf_design_new.argtypes = [pd, n, d, d, d, d, ctypes.POINTER(p)]
        lib.pbrdf_design_from_rows.argtypes = [pd, n, d, ctypes.POINTER(p)]
        lib.pbrdf_design_info.argtypes = [p, ctypes.POINTER(DesignInfo)]
        lib.pbrdf_design_solve.argtypes = [p, n, _FP, _FP]
        lib.pbrdf_design_solve_weighted.argtypes = [p, n, _FP, pd, pd, _FP, _FP]
        lib.pbrdf_design_free.argtypes = [p]
        lib.pbrdf_azzam_solve.argtypes = [pd, n, d, d, d, n, _FP, _FP]
        lib.pbrdf_mueller_validate.argtypes = [_FP, n, d, u8, _FP]
        lib.pbrdf_mueller_repair.argtypes = [_FP, n, d, _FP, u8]
        lib.pbrdf_table_fill.argtypes = [_FP, ctypes.POINTER(FillShape), d, n, ctypes.POINTER(FillProgress),
                                         ctypes.POINTER(FillReport)]
        _lib = lib
    return _lib


def check(code: int, what: str) -> None:
    """Raises CoreError with the core's message (naming the file and the
    problem) unless ``code`` is PBRDF_RESULT_OK."""
    if code != 0:
        lib = library()
        msg = ctypes.create_string_buffer(2048)
        lib.pbrdf_last_error(msg, len(msg))
        desc = lib.pbrdf_result_description(code).decode()
        raise CoreError(f"{msg.value.decode(errors='replace') or desc} (in {what})", code)


class Bsdf:
    """An opened table, polarized, spectral (4 wavelengths per query) unless
    ``wavelength`` fixes one band. ``sampling`` is "proxy" (``alpha_sample``
    a roughness or "auto") or "tabulated"; ``precision`` is "single" or
    "half". ``info`` holds the layout in memory and the sampling proxy."""

    def __init__(self, filename, wavelength: float | None = None, polarized: bool = True,
                 alpha_sample: float | str = 0.1, precision: str = "single", sampling: str = "proxy"):
        lib = library()
        o = lib.pbrdf_options_default()
        if sampling not in SAMPLINGS:
            raise ValueError(f"{filename}: sampling must be 'proxy' or 'tabulated', got {sampling!r}")
        o.sampling = SAMPLINGS.index(sampling)
        if wavelength is not None:  # the core checks the range
            o.wavelength, o.fixed_wavelength = float(wavelength), 1
        o.polarized = 1 if polarized else 0
        if alpha_sample != "auto":
            o.alpha_sample = float(alpha_sample)
            if o.alpha_sample == 0.0:  # the C ABI's "auto"
                raise ValueError(f"{filename}: alpha_sample must be positive or 'auto', got 0")
        else:
            o.alpha_sample = 0.0
        if precision not in ("single", "half"):
            raise ValueError(f"{filename}: precision must be 'single' or 'half', got {precision!r}")
        o.precision = {"single": 0, "half": 1}[precision]
        self._h = ctypes.c_void_p()
        code = lib.pbrdf_bsdf_new(os.fsencode(filename), ctypes.byref(o), ctypes.byref(self._h))
        if code != 0:
            self._h = None
            check(code, "pbrdf_bsdf_new")
        info = _Info()
        check(lib.pbrdf_bsdf_info(self._h, ctypes.byref(info)), "pbrdf_bsdf_info")
        self.info = {name: getattr(info, name) for name, _ in _Info._fields_}
        self.info["shape"] = tuple(info.shape)
        self.warnings = [lib.pbrdf_bsdf_warning(self._h, i).decode()
                         for i in range(lib.pbrdf_bsdf_warning_count(self._h))]
        bands = ctypes.POINTER(ctypes.c_double)()
        check(lib.pbrdf_bsdf_bands(self._h, ctypes.byref(bands)), "pbrdf_bsdf_bands")
        self.band_centres = [bands[i] for i in range(info.bands_held)]
        self.shape = tuple(info.shape)
        self.values_per_query = info.values_per_query
        self.polarized = polarized
        self.fixed_wavelength = wavelength is not None

    def __del__(self):
        if getattr(self, "_h", None):
            library().pbrdf_bsdf_free(self._h)

    def table(self):
        """The table as the core loaded and checked it: the grids (φd, θd, θh
        in radians, band centres in nm) with their spacings, and the matrices
        as a float32 array (φd, θd, θh, bands, 4, 4), copied out of the core."""
        lib = library()
        v = _TableView()
        check(lib.pbrdf_bsdf_table(self._h, ctypes.byref(v)), "pbrdf_bsdf_table")
        try:
            if v.precision != 0 or v.entries != 16:
                raise ValueError("Bsdf.table: needs a polarized single-precision handle")
            grids = [np.ctypeslib.as_array(a.values, (a.len,)).copy() for a in v.axes]
            data = np.ctypeslib.as_array(ctypes.cast(v.data, ctypes.POINTER(ctypes.c_float)), (v.len,))
            m = data.reshape(tuple(len(g) for g in grids) + (4, 4)).copy()
        finally:
            check(lib.pbrdf_bsdf_release_table(self._h), "pbrdf_bsdf_release_table")
        return grids, [SPACINGS[a.spacing] for a in v.axes], m

    def tabulated(self) -> dict:
        """The tabulated sampling distributions (built now if they are not
        yet), copied out of the core: ``vers_edges`` (1 − cos θh at the bin edges),
        ``marginal`` (slice, θh bin + 1), ``conditional`` and ``density``
        (slice, θh bin, φh bin [+ 1]), ``cosine_weight``; ``info`` is
        refreshed (``tabulated_bytes``, ``tabulated_seconds``)."""
        lib = library()
        v = _TabulatedView()
        check(lib.pbrdf_bsdf_tabulated(self._h, ctypes.byref(v)), "pbrdf_bsdf_tabulated")
        ni, nh, nphi = v.n_theta_i, v.n_theta_h, v.n_phi
        out = {"vers_edges": np.ctypeslib.as_array(v.vers_edges, (nh + 1,)).copy(),
               "marginal": np.ctypeslib.as_array(v.marginal, (ni, nh + 1)).copy(),
               "conditional": np.ctypeslib.as_array(v.conditional, (ni, nh, nphi + 1)).copy(),
               # Stored with the slices innermost.
               "density": np.ctypeslib.as_array(v.density, (nh, nphi, ni)).transpose(2, 0, 1).copy(),
               "cosine_weight": v.cosine_weight, "margin": v.margin}
        info = _Info()
        check(lib.pbrdf_bsdf_info(self._h, ctypes.byref(info)), "pbrdf_bsdf_info")
        self.info.update(tabulated_bytes=info.tabulated_bytes, tabulated_seconds=info.tabulated_seconds)
        return out

    def _batch(self, what, wi, wo=None, wavelengths=None, sample1=None, sample2=None, needs_wavelengths=True):
        """A _Batch over float32 copies of the inputs, and those copies (to
        keep alive while the core reads them)."""
        if needs_wavelengths and wavelengths is None and not self.fixed_wavelength:
            raise ValueError(f"Bsdf.{what}: wavelengths are needed (the BSDF renders all bands)")
        keep = [np.ascontiguousarray(wi, np.float32)]
        n = keep[0].shape[1]
        # Spectral batches carry wavelengths even where they are not read (pdf).
        keep.append(np.ascontiguousarray(np.broadcast_to(0.0 if wavelengths is None else wavelengths, (4, n)), np.float32))
        q = _Batch()
        q.n = n
        for k in range(3):
            q.wi[k] = keep[0][k].ctypes.data_as(_FP)
        for k in range(4):
            q.wavelengths[k] = keep[1][k].ctypes.data_as(_FP)
        if wo is not None:
            keep.append(np.ascontiguousarray(wo, np.float32))
            for k in range(3):
                q.wo[k] = keep[-1][k].ctypes.data_as(_FP)
        if sample1 is not None:
            keep += [np.ascontiguousarray(sample1, np.float32), np.ascontiguousarray(sample2, np.float32)]
            q.sample1 = keep[-2].ctypes.data_as(_FP)
            q.sample2[0], q.sample2[1] = keep[-1][0].ctypes.data_as(_FP), keep[-1][1].ctypes.data_as(_FP)
        return q, keep

    def _values(self, out: np.ndarray) -> np.ndarray:
        """The core's component-major values as (n, 4, 4, channels) or (n, channels)."""
        n = out.shape[1]
        ch = self.values_per_query // (16 if self.polarized else 1)
        return out.T.reshape((n, 4, 4, ch) if self.polarized else (n, ch))

    def eval(self, wi, wo, wavelengths=None, mode: int = RADIANCE) -> np.ndarray:
        """BSDF·cosθo for local directions wi, wo (3, n) at ``wavelengths``
        (nm, broadcast to (4, n); needed unless the BSDF has a fixed
        wavelength): (n, 4, 4, channels) when polarized, else (n, channels)."""
        q, _keep = self._batch("eval", wi, wo, wavelengths)
        out = np.empty((self.values_per_query, q.n), np.float32)
        check(library().pbrdf_eval_batch(self._h, ctypes.byref(q), mode, out.ctypes.data_as(_FP)), "pbrdf_eval_batch")
        return self._values(out)

    def pdf(self, wi, wo) -> np.ndarray:
        """Density (solid angle) of ``sample`` choosing wo given wi, (3, n) each: (n,)."""
        q, _keep = self._batch("pdf", wi, wo, needs_wavelengths=False)
        out = np.empty(q.n, np.float32)
        check(library().pbrdf_pdf_batch(self._h, ctypes.byref(q), out.ctypes.data_as(_FP)), "pbrdf_pdf_batch")
        return out

    def sample(self, wi, sample1, sample2, wavelengths=None, mode: int = RADIANCE):
        """Sampled directions for wi (3, n) from random numbers sample1 (n,)
        and sample2 (2, n) at ``wavelengths`` (as ``eval``): (wo (3, n),
        pdf (n,), weight as ``eval``'s values)."""
        q, _keep = self._batch("sample", wi, wavelengths=wavelengths, sample1=sample1, sample2=sample2)
        wo, pdf = np.empty((3, q.n), np.float32), np.empty(q.n, np.float32)
        out = np.empty((self.values_per_query, q.n), np.float32)
        check(library().pbrdf_sample_batch(self._h, ctypes.byref(q), mode, wo.ctypes.data_as(_FP),
                                           pdf.ctypes.data_as(_FP), out.ctypes.data_as(_FP)), "pbrdf_sample_batch")
        return wo, pdf, self._values(out)

"""The Rust core's BSDF through its C ABI (ctypes), on numpy arrays: the
same lookup the plugin runs, without Mitsuba's light transport."""

from __future__ import annotations

import ctypes

import numpy as np

from . import library_path

RADIANCE, IMPORTANCE = 0, 1


class _Options(ctypes.Structure):
    _fields_ = [("alpha_sample", ctypes.c_float), ("wavelength", ctypes.c_float), ("polarized", ctypes.c_bool),
                ("color", ctypes.c_uint32), ("precision", ctypes.c_uint32)]


class _Info(ctypes.Structure):
    _fields_ = [("shape", ctypes.c_size_t * 4), ("channels", ctypes.c_size_t), ("entries", ctypes.c_size_t),
                ("values_per_query", ctypes.c_size_t), ("zero_copy", ctypes.c_bool), ("entries_held", ctypes.c_size_t),
                ("bands_held", ctypes.c_size_t), ("precision", ctypes.c_uint32), ("table_bytes", ctypes.c_size_t),
                ("convert_seconds", ctypes.c_double), ("alpha_sample", ctypes.c_float),
                ("cosine_weight", ctypes.c_float)]


_FP = ctypes.POINTER(ctypes.c_float)


class _Batch(ctypes.Structure):
    _fields_ = [("n", ctypes.c_size_t), ("wi", _FP * 3), ("wo", _FP * 3), ("wavelengths", _FP * 4),
                ("sample1", _FP), ("sample2", _FP * 2), ("active", ctypes.POINTER(ctypes.c_uint8))]


_lib = None


def _core():
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(library_path())
        lib.pbrdf_options_default.restype = _Options
        lib.pbrdf_bsdf_new.argtypes = [ctypes.c_char_p, ctypes.POINTER(_Options), ctypes.POINTER(ctypes.c_void_p),
                                       ctypes.c_char_p, ctypes.c_size_t]
        lib.pbrdf_bsdf_info.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Info)]
        lib.pbrdf_bsdf_free.argtypes = [ctypes.c_void_p]
        lib.pbrdf_eval_batch.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Batch), ctypes.c_uint32, _FP]
        lib.pbrdf_bsdf_error.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t]
        if lib.pbrdf_abi_version() != 2:
            raise ImportError(f"{library_path()}: C ABI version {lib.pbrdf_abi_version()}, expected 2")
        _lib = lib
    return _lib


class Bsdf:
    """An opened table, polarized, spectral (4 wavelengths per query) unless
    ``wavelength`` fixes one band. ``alpha_sample`` is a roughness or "auto";
    ``precision`` is "single" or "half". ``info`` holds the layout in memory
    and the sampling proxy."""

    def __init__(self, filename, wavelength: float | None = None, polarized: bool = True,
                 alpha_sample: float | str = 0.1, precision: str = "single"):
        lib = _core()
        o = lib.pbrdf_options_default()
        o.wavelength = -1.0 if wavelength is None else float(wavelength)
        o.polarized = polarized
        o.alpha_sample = 0.0 if alpha_sample == "auto" else float(alpha_sample)
        o.precision = {"single": 0, "half": 1}[precision]
        self._h = ctypes.c_void_p()
        msg = ctypes.create_string_buffer(2048)
        if lib.pbrdf_bsdf_new(str(filename).encode(), ctypes.byref(o), ctypes.byref(self._h), msg, len(msg)) != 0:
            raise ValueError(msg.value.decode())
        info = _Info()
        lib.pbrdf_bsdf_info(self._h, ctypes.byref(info))
        self.info = {name: getattr(info, name) for name, _ in _Info._fields_}
        self.shape = tuple(info.shape)
        self.values_per_query = info.values_per_query
        self.polarized = polarized

    def __del__(self):
        if getattr(self, "_h", None):
            _core().pbrdf_bsdf_free(self._h)

    def eval(self, wi, wo, wavelengths=None, mode: int = RADIANCE) -> np.ndarray:
        """BSDF·cosθo for local directions wi, wo (3, n): (n, 4, 4, channels)
        when polarized, else (n, channels)."""
        wi = np.ascontiguousarray(wi, np.float32)
        wo = np.ascontiguousarray(wo, np.float32)
        n = wi.shape[1]
        wl = np.ascontiguousarray(np.broadcast_to(550.0 if wavelengths is None else wavelengths, (4, n)), np.float32)
        q = _Batch()
        q.n = n
        for k in range(3):
            q.wi[k] = wi[k].ctypes.data_as(_FP)
            q.wo[k] = wo[k].ctypes.data_as(_FP)
        for k in range(4):
            q.wavelengths[k] = wl[k].ctypes.data_as(_FP)
        out = np.empty((self.values_per_query, n), np.float32)
        r = _core().pbrdf_eval_batch(self._h, ctypes.byref(q), mode, out.ctypes.data_as(_FP))
        if r != 0:
            msg = ctypes.create_string_buffer(2048)
            _core().pbrdf_bsdf_error(self._h, msg, len(msg))
            raise RuntimeError(msg.value.decode() or f"pbrdf_eval_batch failed with code {r}")
        ch = self.values_per_query // (16 if self.polarized else 1)
        return out.T.reshape((n, 4, 4, ch) if self.polarized else (n, ch))

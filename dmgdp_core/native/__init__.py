"""Native CPU kernels, compiled on first use with the machine's C compiler.

Mish is elementwise: eager torch runs it as several passes over memory (the exp-form in
`networks.py`), a fused C loop as one, vectorised by gcc through glibc's libmvec. The library is
built for this CPU (-march=native) into ~/.cache/dmgdp/native, named by a hash of the source, the
compiler flags and the CPU's feature flags, and written atomically so parallel trials can race
safely. Without a compiler (or with DMGDP_NATIVE=0) the torch version runs instead.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import subprocess
import tempfile
import warnings
from pathlib import Path

SOURCE = Path(__file__).with_name("mish.c")
# -ffast-math is what lets gcc call the vectorised expf; NaN still propagates through x * (...).
FLAGS = ["-O3", "-march=native", "-ffast-math", "-fPIC", "-shared"]

_library: ctypes.CDLL | None = None
_tried = False


def _cpu_signature() -> str:
    try:
        flags = next(line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags"))
    except (OSError, StopIteration):
        flags = ""
    return platform.machine() + flags


def _build() -> ctypes.CDLL:
    key = hashlib.sha256(SOURCE.read_bytes() + " ".join(FLAGS).encode() + _cpu_signature().encode()).hexdigest()[:16]
    cache = Path(os.environ.get("DMGDP_CACHE", Path.home() / ".cache" / "dmgdp")) / "native"
    target = cache / f"mish-{key}.so"
    if not target.exists():
        cache.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=cache, suffix=".so")
        os.close(fd)
        try:
            subprocess.run([os.environ.get("CC", "gcc"), *FLAGS, str(SOURCE), "-o", tmp, "-lm"], check=True,
                           capture_output=True, text=True, timeout=120)
            os.replace(tmp, target)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    lib = ctypes.CDLL(str(target))
    for fn, pointers in ((lib.mish_forward, 2), (lib.mish_backward, 3), (lib.mish_forward_bf16, 2),
                         (lib.mish_backward_bf16, 3)):
        fn.argtypes = [ctypes.c_void_p] * pointers + [ctypes.c_size_t]
        fn.restype = None
    lib.mish_bf16_init()
    return lib


def mish_library() -> ctypes.CDLL | None:
    """The compiled kernels, or None (torch fallback). Built at most once per process."""
    global _library, _tried
    if not _tried:
        _tried = True
        if os.environ.get("DMGDP_NATIVE", "1") != "0":
            try:
                _library = _build()
            except (OSError, subprocess.SubprocessError) as exc:
                detail = getattr(exc, "stderr", "") or exc
                warnings.warn(f"native Mish kernel unavailable, using the torch version: {detail}", stacklevel=2)
    return _library

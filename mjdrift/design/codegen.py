"""CasADi functions as native code: generated C, compiled once per machine and cached.

:func:`native` returns a CasADi function that evaluates like ``fn`` from a shared library built
from CasADi's own C code generation of ``fn`` (the one symbolic definition: nothing is written
twice), else ``fn`` itself. The library is cached under the user cache
(:func:`mjdrift.resources.user_cache_dir`, ``codegen/<name>-<key>.so``, the key a hash of the
generated source and the compiler's flags), so a machine compiles each function once (about
0.5 s) and every later process only loads it (a few ms). Nothing happens at import.

The fallback is silent and complete: no C compiler (``$CC``, else ``cc``), a failed or slow
compilation, an unwritable cache or a library that does not load all give ``fn``, the CasADi
virtual machine, with the same results. The compilation keeps IEEE semantics
(``-ffp-contract=off``, no fast-math): the library's results are bit-identical to the virtual
machine's, which performs the same operations in the same order (checked in the tests).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

# No contraction into fused multiply-adds and no fast-math: the virtual machine's rounding.
CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")
COMPILE_TIMEOUT_S = 120.0


def native(fn, cache_dir: str | Path | None = None):
    """``fn`` (a CasADi Function) as a compiled external of the same name, inputs and outputs;
    ``fn`` itself when it cannot be compiled or loaded. ``cache_dir`` defaults to
    ``<user cache>/codegen``."""
    try:
        import casadi as ca

        compiler = shutil.which(os.environ.get("CC") or "cc")
        if compiler is None:
            return fn
        cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        cg.add(fn)
        source = cg.dump()
        key = hashlib.sha256("\0".join((source, ca.__version__, *CFLAGS)).encode())
        if cache_dir is None:
            from mjdrift.resources import user_cache_dir

            cache_dir = user_cache_dir() / "codegen"
        library = Path(cache_dir) / f"{fn.name()}-{key.hexdigest()[:16]}.so"
        if not library.exists():
            _compile(compiler, source, library)
        return ca.external(fn.name(), str(library))
    except Exception:  # noqa: BLE001 - any failure leaves the virtual machine, same results
        return fn


def _compile(compiler: str, source: str, library: Path) -> None:
    """``source`` compiled into ``library``, written under a temporary name and renamed: two
    processes compiling at once each write a whole library, and a reader never sees half."""
    library.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=library.parent) as tmp:
        c_file, so_file = Path(tmp) / "fn.c", Path(tmp) / "fn.so"
        c_file.write_text(source)
        subprocess.run([compiler, *CFLAGS, "-o", str(so_file), str(c_file), "-lm"],
                       check=True, capture_output=True, timeout=COMPILE_TIMEOUT_S)
        os.replace(so_file, library)

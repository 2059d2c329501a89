"""Compile CasADi functions to C and load them (the NMPC's QP builder, the look-back's local
correction), in the foreground or on a background thread.

``jit_compile(f)`` generates ``f``'s C source with CasADi's code generator, hashes it (with the
flags, the compiler and the CasADi version) and looks for ``cache_dir()/jit/<name>-<hash>.so``.
A cached library loads at once; otherwise the system C compiler builds it (seconds for the NMPC's
QP builder: see benchmarks/README.md), either before ``jit_compile`` returns (``wait=True``) or
on the process's single JIT worker thread (``wait=False``): the caller keeps using the
interpreted function and swaps in the compiled one when :meth:`JitJob.done` says so. The library is written atomically,
so a compile that is interrupted leaves nothing behind in the cache.

The worker is one daemon thread per process, started on first use, compiling one library at a time
(jobs for the same library are shared); at interpreter exit a compile still running is killed (its
library is simply built again next time).
"""

from __future__ import annotations

import atexit
import hashlib
import os
import queue
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import Future
from pathlib import Path

JIT_CFLAGS = ("-O1", "-shared", "-fPIC")
"""Flags of the JIT compile: -O1 builds faster QPs than -O0 for a longer compile (see benchmarks/README.md)."""


class JitJob:
    """One compile: :meth:`done` (never blocks), :meth:`load` -> ``(function or None, status)``.

    ``status`` is ``"cached"`` (the library was there), ``"compiled"``, or why there is no compiled
    function (``"no C compiler"``, ``"compile failed: ..."``, an exception)."""

    def __init__(self, name: str, lib: Path | None, future: Future):
        self.name, self.lib, self._future = name, lib, future

    def done(self) -> bool:
        return self._future.done()

    def wait(self, timeout: float | None = None) -> None:
        """Block until the compile has finished (or ``timeout`` seconds have passed)."""
        try:
            self._future.result(timeout)
        except Exception:  # noqa: BLE001 - reported by load()
            pass

    def load_verified(self, f):
        """:meth:`load`, then :func:`verified` against the interpreted function ``f``: ``(compiled, status)``
        when it gives ``f``'s outputs bitwise, else ``(None, reason)``; blocks until done."""
        g, status = self.load()
        return verified(f, g, status) if g is not None else (None, status)

    def load(self):
        """``(casadi.Function, status)`` from the library, or ``(None, reason)``; blocks until done."""
        import casadi as ca

        try:
            status = self._future.result()
        except Exception as e:  # noqa: BLE001
            return None, f"{type(e).__name__}: {e}"
        if status not in ("cached", "compiled"):
            return None, status
        try:
            return ca.external(self.name, str(self.lib)), status
        except Exception as e:  # noqa: BLE001
            return None, f"{type(e).__name__}: {e}"


def _finished(status: str) -> Future:
    fut: Future = Future()
    fut.set_result(status)
    return fut


class _Worker:
    """The process's JIT worker thread (daemon) and its queue; one compile at a time."""

    def __init__(self):
        self.lock = threading.Lock()
        self.jobs: dict[Path, Future] = {}
        self.queue: queue.Queue = queue.Queue()
        self.thread: threading.Thread | None = None
        self.proc: subprocess.Popen | None = None

    def submit(self, lib: Path, build) -> Future:
        with self.lock:
            fut = self.jobs.get(lib)
            if fut is not None and (not fut.done() or lib.is_file()):   # running, queued or built
                return fut
            fut = Future()
            self.jobs[lib] = fut
            self.queue.put((fut, build))
            if self.thread is None or not self.thread.is_alive():
                self.thread = threading.Thread(target=self._run, name="llampc-jit", daemon=True)
                self.thread.start()
            return fut

    def _run(self) -> None:
        while True:
            fut, build = self.queue.get()
            if fut.set_running_or_notify_cancel():
                try:
                    fut.set_result(build(self))
                except Exception as e:  # noqa: BLE001
                    fut.set_exception(e)

    def kill(self) -> None:
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.kill()


_WORKER = _Worker()
atexit.register(lambda: _WORKER.kill())


def _reset_after_fork() -> None:   # a forked child has no worker thread: start from scratch
    global _WORKER
    _WORKER = _Worker()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_after_fork)


def _build(cc: str, cflags, src_text: bytes, name: str, lib: Path, worker: _Worker | None = None) -> str:
    """Compile ``src_text`` into ``lib`` (atomically); ``"compiled"`` or why not."""
    from .fileio import atomic_write_bytes

    if lib.is_file():
        return "cached"
    with tempfile.TemporaryDirectory(prefix="llampc-jit-") as tmp:
        src, out = Path(tmp, f"{name}.c"), Path(tmp, f"{name}.so")
        src.write_bytes(src_text)
        proc = subprocess.Popen([cc, *cflags, str(src), "-o", str(out)], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        if worker is not None:
            worker.proc = proc
        try:
            _, err = proc.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()
            return "compile failed: timed out after 600 s"
        finally:
            if worker is not None:
                worker.proc = None
        if proc.returncode != 0:
            return f"compile failed: {err.decode(errors='replace').strip()[:200]}"
        atomic_write_bytes(lib, out.read_bytes())
    return "compiled"


def jit_compile(f, cflags=JIT_CFLAGS, compiler: str | None = None, wait: bool = True) -> JitJob:
    """A :class:`JitJob` compiling ``f`` (a ``casadi.Function``) to a shared library.

    The compiler is ``compiler``, else ``$CC``, else ``gcc`` / ``cc`` on the PATH. ``wait=True``:
    compiled before this returns; ``wait=False``: queued on the JIT worker thread unless cached.
    Never raises: failures come back as the job's status."""
    import casadi as ca

    from .planning.cache import cache_dir

    name = f.name()
    cc = compiler or os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc or not shutil.which(cc):
        return JitJob(name, None, _finished("no C compiler"))
    try:
        with tempfile.TemporaryDirectory(prefix="llampc-jitsrc-") as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(f)
            cg.generate(tmp + os.sep)
            src_text = Path(tmp, f"{name}.c").read_bytes()
        h = hashlib.sha256()
        for part in (src_text, repr(tuple(cflags)).encode(), os.path.basename(cc).encode(), ca.__version__.encode()):
            h.update(part)
            h.update(b"|")
        lib = cache_dir() / "jit" / f"{name}-{h.hexdigest()[:32]}.so"
    except Exception as e:  # noqa: BLE001 - any failure: the caller keeps the interpreted function
        return JitJob(name, None, _finished(f"{type(e).__name__}: {e}"))
    if lib.is_file():
        return JitJob(name, lib, _finished("cached"))
    if wait:
        try:
            return JitJob(name, lib, _finished(_build(cc, tuple(cflags), src_text, name, lib)))
        except Exception as e:  # noqa: BLE001
            return JitJob(name, lib, _finished(f"{type(e).__name__}: {e}"))
    worker = _WORKER
    return JitJob(name, lib, worker.submit(lib, lambda w: _build(cc, tuple(cflags), src_text, name, lib, w)))


def verified(f, g, status: str):
    """``(g, status)`` when the compiled ``g`` gives exactly the outputs of the interpreted ``f`` (bitwise,
    NaN equal to NaN) at a seeded random point in ``[-1, 1]``, else ``(None, reason)``: a compiled function
    is swapped in only when it cannot change a result."""
    import numpy as np

    rng = np.random.default_rng(0)
    args = [rng.uniform(-1.0, 1.0, f.size_in(i)) for i in range(f.n_in())]
    try:
        same = all(np.array_equal(np.asarray(a.full()), np.asarray(b.full()), equal_nan=True)
                   for a, b in zip(f.call(args), g.call(args), strict=True))
    except Exception:  # noqa: BLE001
        same = False
    return (g, status) if same else (None, "compiled function differs from the interpreted one")

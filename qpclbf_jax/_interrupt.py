"""A Ctrl-C latch for long runs: an interrupt that compiled code swallows is still honoured at the next checkpoint.

Python raises `KeyboardInterrupt` from its SIGINT handler the next time the main thread runs bytecode. A C++ extension
that polls for signals while it works (XLA compiling a large program does) can receive that exception and clear it,
so the run went on to completion and was committed as `complete` although the user had pressed Ctrl-C (seen under
load in `tests/test_results_io.py`). `sigint_latched()` installs a handler that both raises (the usual, immediate
interrupt) and sets a latch; `raise_if_interrupted()` re-raises at the library's checkpoints — every progress message
and chunk update, and before a result is committed — so a swallowed interrupt stops the run there.

Where Python itself would swallow the exception — the handler runs inside a garbage-collector callback (JAX registers
one) or a `__del__` — raising prints "Exception ignored in ..." with a traceback on the user's terminal and stops
nothing (seen in CI: SIGINT landed in `jax._src.lib._xla_gc_callback`). There the handler only latches, and the next
checkpoint raises.
"""

import contextlib
import gc
import signal
import threading

_LATCH = threading.Event()


def _in_unraisable_context(frame) -> bool:
    """Whether `frame` runs inside a gc callback or a `__del__`, where a raised exception is printed and dropped."""
    callbacks = {getattr(cb, "__code__", None) for cb in gc.callbacks}
    while frame is not None:
        if frame.f_code in callbacks or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def _handler(signum, frame):
    _LATCH.set()
    if not _in_unraisable_context(frame):
        raise KeyboardInterrupt


def raise_if_interrupted() -> None:
    """Raise `KeyboardInterrupt` if a SIGINT arrived inside `sigint_latched` (whether or not it was swallowed)."""
    if _LATCH.is_set():
        raise KeyboardInterrupt


@contextlib.contextmanager
def sigint_latched():
    """SIGINT raises `KeyboardInterrupt` as usual and is also latched for `raise_if_interrupted` (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _LATCH.clear()
    old = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        _LATCH.clear()

"""Host memory: handing the heap that numpy temporaries freed back to the operating system."""

import sys

# Problems from this many observations on are worth it (see below); smaller ones free little.
TRIM_AFTER_OBSERVATIONS = 100_000


def return_freed_host_memory() -> None:
    """Hand the heap memory freed by host-side temporaries (file parsing, `Problem.build`'s
    sort and pair lists) back to the OS before a solve allocates its own buffers.

    They make hundreds of MB at 1M observations. glibc's malloc serves arrays below its
    (adaptive, up to 32 MB) mmap threshold from its heap and keeps them there once freed, so
    they would stay in the resident set during the solve; the figures are in
    docs/performance.md. A no-op where the C library has no ``malloc_trim``.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError, TypeError):  # musl and others have no malloc_trim
        pass

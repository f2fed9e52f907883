"""Process-wide JAX settings orad relies on.

Compiled programs are cached on disk ($ORAD_HOME/jax-cache) so that a resumed run, a second seed sweep or
the next evaluation does not pay XLA's compile time again (about 6 s of a 12 s short run on 2 cores).
Every program is cached, however short its compile: a fresh process (a sweep worker, an `orad attack`) compiles
dozens of sub-second programs, and caching them all took a fifth off the subprocess-heavy tests for ~4 MB of
disk. Set ORAD_JAX_CACHE_MIN_COMPILE_S to cache only slower compiles, JAX_COMPILATION_CACHE_DIR to use another
folder, or ORAD_JAX_CACHE=0 to turn the cache off. Several processes may share the folder (a sweep's workers,
the tests' two workers): JAX locks it around each read and write.
"""

from __future__ import annotations

import os

_configured = False
CACHE_MAX_BYTES = 4 * 2**30  # least recently used entries go beyond this


def configure() -> None:
    global _configured
    if _configured:
        return
    _configured = True
    import jax

    from orad.data.registry import orad_home

    if os.environ.get("ORAD_JAX_CACHE", "1") != "0":
        folder = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(orad_home() / "jax-cache")
        jax.config.update("jax_compilation_cache_dir", folder)
        threshold = os.environ.get("ORAD_JAX_CACHE_MIN_COMPILE_S", "0")
        try:
            seconds = float(threshold)
        except ValueError:
            from orad.errors import ConfigError

            raise ConfigError(f"ORAD_JAX_CACHE_MIN_COMPILE_S must be a number of seconds (got {threshold!r})") from None
        jax.config.update("jax_persistent_cache_min_compile_time_secs", seconds)
        # A size limit is what makes JAX lock the folder while it reads or writes an entry (without one it
        # writes in place, so a second process could read half a file: a warning and a recompile). The limit
        # itself is never reached in practice (a 114-run sweep's cache is tens of MB).
        jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)

"""Process-wide JAX settings orad relies on.

Compiled programs are cached on disk ($ORAD_HOME/jax-cache) so that a resumed run, a second seed sweep or
the next evaluation does not pay XLA's compile time again (about 6 s of a 12 s short run on 2 cores).
Every program is cached, however short its compile: a fresh process (a sweep worker, an `orad attack`) compiles
dozens of sub-second programs, and caching them all took a fifth off the subprocess-heavy tests for ~4 MB of
disk. Set ORAD_JAX_CACHE_MIN_COMPILE_S to cache only slower compiles, JAX_COMPILATION_CACHE_DIR to use another
folder, or ORAD_JAX_CACHE=0 to turn the cache off.
"""

from __future__ import annotations

import os

_configured = False


def configure() -> None:
    global _configured
    if _configured:
        return
    _configured = True
    import jax

    from orad.data.registry import orad_home

    if os.environ.get("ORAD_JAX_CACHE", "1") != "0":
        # JAX_COMPILATION_CACHE_DIR picks the folder only: the threshold below applies there too
        folder = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(orad_home() / "jax-cache")
        jax.config.update("jax_compilation_cache_dir", folder)
        threshold = os.environ.get("ORAD_JAX_CACHE_MIN_COMPILE_S", "0")
        try:
            seconds = float(threshold)
        except ValueError:
            from orad.errors import ConfigError

            raise ConfigError(f"ORAD_JAX_CACHE_MIN_COMPILE_S must be a number of seconds (got {threshold!r})") from None
        jax.config.update("jax_persistent_cache_min_compile_time_secs", seconds)

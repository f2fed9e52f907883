"""orad's process-wide JAX settings: where compiled programs are cached, and which ones."""

from __future__ import annotations

import jax
import pytest

from orad import jaxsetup
from orad.errors import ConfigError

SETTINGS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")


@pytest.fixture
def configure(monkeypatch, tmp_path):
    """jaxsetup.configure() run afresh from JAX's defaults under the given environment; this process's
    settings restored afterwards."""
    saved = {name: getattr(jax.config, name) for name in SETTINGS}
    monkeypatch.setenv("ORAD_HOME", str(tmp_path / "home"))
    for name in ("JAX_COMPILATION_CACHE_DIR", "ORAD_JAX_CACHE_MIN_COMPILE_S", "ORAD_JAX_CACHE"):
        monkeypatch.delenv(name, raising=False)

    def run(**env) -> tuple:
        for name, value in env.items():
            monkeypatch.setenv(name, value)
        jax.config.update("jax_compilation_cache_dir", None)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)  # JAX's default
        monkeypatch.setattr(jaxsetup, "_configured", False)
        jaxsetup.configure()
        return tuple(getattr(jax.config, name) for name in SETTINGS)

    yield run
    for name, value in saved.items():
        jax.config.update(name, value)


def test_programs_are_cached_under_orad_home_or_the_folder_jax_is_given_with_every_compile_kept(configure, tmp_path):
    assert configure() == (str(tmp_path / "home" / "jax-cache"), 0.0)
    # another folder changes the folder only: short compiles are still cached (JAX's own default is 1 s)
    assert configure(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "shared")) == (str(tmp_path / "shared"), 0.0)


def test_the_threshold_and_the_switch_are_read_from_the_environment(configure, tmp_path):
    assert configure(ORAD_JAX_CACHE_MIN_COMPILE_S="2.5") == (str(tmp_path / "home" / "jax-cache"), 2.5)
    assert configure(ORAD_JAX_CACHE="0") == (None, 1.0)  # no cache: JAX's settings untouched
    with pytest.raises(ConfigError, match=r"ORAD_JAX_CACHE_MIN_COMPILE_S must be a number of seconds \(got 'soon'\)"):
        configure(ORAD_JAX_CACHE="1", ORAD_JAX_CACHE_MIN_COMPILE_S="soon")

"""Shared pytest configuration.

The library never changes JAX's global configuration on import (DESIGN: "enable x64 at
the entry points"); the test session is such an entry point, so float64 is switched on
once here for every test, and restored when the session ends. Tests must therefore not
create JAX arrays at module import time (collection runs before fixtures).
"""

import jax
import pytest


@pytest.fixture(scope="session", autouse=True)
def enable_x64():
    """float64 for the whole test session (reference checks need it)."""
    old = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", old)

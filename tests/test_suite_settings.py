"""The suite's own compilation settings (tests/conftest.py) reach the tests they are meant for."""

import jax
import pytest

from conftest import XLA_DEFAULTS


def test_small_problems_compile_with_most_optimizations_off():
    assert jax.config.read("jax_disable_most_optimizations") is (not XLA_DEFAULTS)


@pytest.mark.optimized
def test_tests_marked_optimized_compile_with_the_defaults():
    assert jax.config.read("jax_disable_most_optimizations") is False


def test_the_setting_is_restored_after_an_optimized_test():
    from helpers import fully_optimized

    with fully_optimized():
        assert jax.config.read("jax_disable_most_optimizations") is False
    assert jax.config.read("jax_disable_most_optimizations") is (not XLA_DEFAULTS)

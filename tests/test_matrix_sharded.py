"""simulate_matrix sharded over forced CPU devices equals the single-device result."""

import textwrap

import pytest

from tests.helpers.subprocess import device_env, run_python

SCRIPT = textwrap.dedent(
    """
    import numpy as np, epvajax as e, jax
    assert jax.device_count() == 4, jax.devices()
    p = e.default_params()
    ops = [e.OperatingPoint(30, 24, 0.3, lag) for lag in (3.0, 3.5, 4.0, 4.5, 5.0)]
    one = e.simulate_matrix(p, ops)
    four = e.simulate_matrix(p, ops, n_devices=4)  # 5 points padded to 8 over 4 devices
    assert four.lift.shape == one.lift.shape == (5, 600)
    np.testing.assert_allclose(np.asarray(four.lift), np.asarray(one.lift), atol=2e-7)
    print("OK")
    """
)


@pytest.mark.slow
def test_sharded_matrix_equals_single_device():
    out = run_python(SCRIPT, env=device_env(4, cpu_only=True), timeout=600,
                     what="sharded simulate_matrix")
    assert "OK" in out

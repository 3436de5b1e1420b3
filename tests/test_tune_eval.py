"""The intake evaluation's figures (``epvajax.tune.evaluate_intake``) from known records."""

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from epvajax.tune._tune import _eval_summary


def _records(peaks_mm, refs_mm, n_open):
    """Records of 2 runs: ``n_open`` open-loop cycles, then the given closed-loop peaks."""
    runs, n = peaks_mm.shape
    closed = np.zeros((runs, n_open + n), bool)
    closed[:, n_open:] = True
    ref = np.concatenate([np.full((runs, n_open), refs_mm[0]), refs_mm[None].repeat(runs, 0)
                          ], axis=1)
    peak = np.concatenate([np.full((runs, n_open), 8.0), peaks_mm], axis=1)
    z = np.zeros_like(peak)
    return dict(closed=closed, reference=ref * 1e-3, peak=peak * 1e-3, lag=z, t_on1=z,
                t_off1=z)


@pytest.mark.slow  # the cost terms' eager jnp ops: a few s
def test_evaluation_figures_and_pooled_three_sigma():
    per, lifts = 4, np.array([9.0, 6.0, 9.0])
    refs = np.repeat(lifts, per)
    rng = np.random.default_rng(0)
    peaks = refs[None] + rng.normal(0, 0.1, (2, refs.size))
    pr = SimpleNamespace(per=per, schedule=SimpleNamespace(lift=jnp.asarray(lifts * 1e-3)))
    ev = _eval_summary(pr, _records(peaks, refs, 3), [10000, 10001])
    err = refs[None] - peaks
    # first closed-loop cycle after each change (steps 2, 3)
    np.testing.assert_allclose(ev["first_errors"], err[:, [per, 2 * per]], atol=1e-12)
    tails = [slice(i * per + per // 2, (i + 1) * per) for i in range(3)]
    steady = np.max(np.abs(np.concatenate([err[:, t] for t in tails], axis=1)), axis=1)
    np.testing.assert_allclose(ev["max_abs_steady"], steady, atol=1e-12)
    # 3 sigma at 9 mm: the tails of steps 1 and 3 about their own means, 1 dof per tail
    dev = [peaks[r, t] - peaks[r, t].mean() for r in range(2) for t in (tails[0], tails[2])]
    dev = np.concatenate(dev)
    assert ev["n_three_sigma"] == dev.size == 8
    assert np.isclose(ev["three_sigma_9mm"], 3 * np.sqrt(np.sum(dev**2) / (dev.size - 4)))
    assert ev["switched"].all()

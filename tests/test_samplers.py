"""Weight samplers and chain diagnostics on problems with known answers."""
import numpy as np
import pytest
from scipy.stats import chisquare

from mcmc_coord.diagnostics import bandwidth_curve, by_chain, effective_sample_size, split_rhat
from mcmc_coord.errors import SamplerError
from mcmc_coord.samplers import IIDSampler, MetropolisSampler, ReplaySampler, expand_weights, read_weight_file

LEVELS = np.array([1.0, 10.0, 100.0])


def test_iid_is_seeded_uniform_and_starts_with_ones():
    a, b = IIDSampler(40, seed=3).draw(3001), IIDSampler(40, seed=3).draw(3001)
    np.testing.assert_array_equal(a, b)
    assert (a[0] == 1).all() and not np.array_equal(a, IIDSampler(40, seed=4).draw(3001))
    counts = [(a[1:] == lv).sum() for lv in LEVELS]
    assert chisquare(counts).pvalue > 0.01


def test_replay_reproduces_the_published_rows_exactly(data_dir):
    rows, names = read_weight_file(data_dir / "kainz2024" / "W_set_monteCarlo_n_10000.mat")
    assert rows.shape == (10000, 40) and names[0] == "addbrev_l"
    model_order = tuple(n.replace("_l", "_r") for n in names[::-1])  # another order, the other leg
    sampler = ReplaySampler(rows, names, model_order)
    w = sampler.draw(10001)
    assert (w[0] == 1).all()
    np.testing.assert_array_equal(w[1:], rows[:, ::-1])
    with pytest.raises(SamplerError, match="holds 10000 rows"):
        sampler.draw(10002)


def test_replay_rejects_mismatches(tmp_path):
    rows = np.array([[1.0, 10.0], [100.0, 1.0]])
    with pytest.raises(SamplerError, match="missing"):
        ReplaySampler(rows, ("a_l", "b_l"), ("a_r", "c_r"))
    with pytest.raises(SamplerError, match="2 columns but 3"):
        ReplaySampler(rows, ("a_l", "b_l", "c_l"), ("a_r", "b_r", "c_r"))
    with pytest.raises(SamplerError, match="outside"):
        ReplaySampler(rows * 2, ("a_l", "b_l"), ("a_r", "b_r"))
    (tmp_path / "w.csv").write_text("sample,w_a_l,w_b_l\n0,1,10\n1,100,1\n")
    r, n = read_weight_file(tmp_path / "w.csv")
    assert n == ("a_l", "b_l") and r.shape == (2, 2)


def test_expand_weights_puts_ones_elsewhere():
    full = expand_weights(("x_l", "y_r", "z_l"), ("z_l", "x_l"), np.array([[10.0, 100.0]]))
    np.testing.assert_array_equal(full, [[100.0, 1.0, 10.0]])


def test_mcmc_with_uniform_target_reproduces_the_uniform_distribution():
    draws = MetropolisSampler(40, seed=1, chains=8, burn_in=50, thin=13, k=3).run(4001)
    w = draws.weights[1:]
    counts = [(w == lv).sum() for lv in LEVELS]
    assert chisquare(counts).pvalue > 0.01
    assert (draws.acceptance == 1).all()
    assert (draws.weights[0] == 1).all() and draws.chain[0] == -1
    assert sorted(set(draws.chain[1:])) == list(range(8))


def test_mcmc_converges_to_a_known_toy_target():
    p = np.array([0.6, 0.3, 0.1])

    def log_target(w):
        return np.log(p[np.searchsorted(LEVELS, w)]).sum(axis=1)

    draws = MetropolisSampler(10, seed=2, chains=8, burn_in=200, thin=5, k=2, log_target=log_target).run(4001)
    freq = np.array([(draws.weights[1:] == lv).mean() for lv in LEVELS])
    np.testing.assert_allclose(freq, p, atol=0.02)
    assert 0.2 < draws.acceptance.mean() < 0.7
    np.testing.assert_allclose(draws.log_target[1:], log_target(draws.weights[1:]))


def test_mcmc_evaluates_its_target_through_any_map():
    calls = []

    def mapper(fn, batches):
        calls.append(len(batches))
        return [fn(b) for b in batches]

    MetropolisSampler(6, chains=4, burn_in=3, thin=1, k=1, log_target=lambda w: -w.sum(axis=1),
                      map_fn=mapper, batches=2).run(9)
    assert calls and all(c == 2 for c in calls)


def test_mcmc_is_the_same_whatever_order_a_map_yields_in():
    """Planted bug: batches joined in the order a cluster finishes them (dask's as_completed)."""
    def reversed_map(fn, batches):
        return list(reversed([fn(b) for b in batches]))

    kw = dict(chains=4, burn_in=5, thin=1, k=1, log_target=lambda w: -np.log(w).sum(axis=1), batches=4)
    a = MetropolisSampler(6, **kw).run(40)
    b = MetropolisSampler(6, map_fn=reversed_map, **kw).run(40)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.log_target, b.log_target)


def test_ess_and_rhat_on_known_chains():
    rng = np.random.default_rng(0)
    iid = rng.normal(size=(4, 2000))
    assert 0.8 * 8000 < effective_sample_size(iid) < 1.2 * 8000
    assert abs(split_rhat(iid) - 1) < 0.01
    rho = 0.9  # AR(1): ESS = n (1 - rho) / (1 + rho)
    x = np.zeros((4, 5000))
    for t in range(1, 5000):
        x[:, t] = rho * x[:, t - 1] + rng.normal(size=4)
    expected = 20000 * (1 - rho) / (1 + rho)
    assert 0.7 * expected < effective_sample_size(x) < 1.3 * expected
    shifted = iid + np.array([[0.0], [0.0], [0.0], [3.0]])
    assert split_rhat(shifted) > 1.1


def test_by_chain_orders_draws():
    values = np.array([9.0, 1.0, 2.0, 3.0, 4.0])
    chain = np.array([-1, 0, 1, 0, 1])
    np.testing.assert_array_equal(by_chain(values, chain), [[1.0, 3.0], [2.0, 4.0]])


def test_bandwidth_curve_by_construction():
    curves = np.zeros((100, 5))
    curves[10] = 2.0  # the band reaches 2 BW only from the 11th sample on
    bw = bandwidth_curve(curves, counts=[10, 11, 100])
    assert bw == {10: 0.0, 11: 2.0, 100: 2.0}


def test_every_sampler_answers_sample_with_draws():
    """One protocol, ``sample(n) -> Draws``: independent samplers record no provenance, a Markov
    chain records its chain and step of every draw; the weights are what ``draw`` gives (planted:
    the replay sampler without ``sample``, caught by the run tests; ``Draws.provenance`` of
    independent draws returning a table, which would write an empty chain record)."""
    import numpy as np

    from mcmc_coord.samplers import Draws, MetropolisSampler

    iid = IIDSampler(6, seed=2)
    d = iid.sample(9)
    assert isinstance(d, Draws) and d.provenance() is None and np.array_equal(d.weights, iid.draw(9))
    chain = MetropolisSampler(6, (1.0, 10.0, 100.0), seed=1, chains=2, burn_in=2, thin=1)
    c = chain.sample(9)
    assert isinstance(c, Draws) and set(c.provenance()) == {"chain", "step", "log_target"}
    assert np.array_equal(c.weights, chain.draw(9)) and c.weights.shape == (9, 6)

"""Tests of ModeChain: the HM-MDP's Markov chain over modes (X, prior, per-step switching)."""

import numpy as np
import pytest

from torchrl_options.envs import ModeChain, check_prior, check_transition_matrix

X3 = np.array([[0.2, 0.5, 0.3], [0.6, 0.1, 0.3], [0.0, 0.25, 0.75]])


@pytest.mark.parametrize(
    "matrix, message",
    [
        ([[0.5, 0.5]], "square"),
        ([[1.0, 0.0], [0.0, 1.0]], "3x3"),
        ([[1.5, -0.5, 0.0], [0, 1, 0], [0, 0, 1]], "non-negative"),
        ([[0.5, 0.4, 0.0], [0, 1, 0], [0, 0, 1]], "row-stochastic"),
        ([[np.nan, 1, 0], [0, 1, 0], [0, 0, 1]], "finite"),
    ],
)
def test_bad_transition_matrix_raises_naming_the_problem(matrix, message):
    with pytest.raises(ValueError, match=message):
        check_transition_matrix(matrix, 3)
    with pytest.raises(ValueError, match="transition_matrix"):
        ModeChain(3, transition_matrix=matrix)


@pytest.mark.parametrize(
    "prior, message",
    [([0.5, 0.5], "shape"), ([1.2, -0.2, 0.0], "non-negative"), ([0.3, 0.3, 0.3], "sum to 1")],
)
def test_bad_prior_raises_naming_the_problem(prior, message):
    with pytest.raises(ValueError, match=message):
        check_prior(prior, 3)
    with pytest.raises(ValueError, match="prior"):
        ModeChain(3, prior=prior)


@pytest.mark.parametrize("prob", [-0.1, 1.5])
def test_step_switch_prob_outside_unit_interval_raises(prob):
    with pytest.raises(ValueError, match="step_switch_prob"):
        ModeChain(2, step_switch_prob=prob)


def test_deterministic_chain_follows_the_permutation_from_the_prior_mode():
    chain = ModeChain(3, transition_matrix=[[0, 1, 0], [0, 0, 1], [1, 0, 0]], prior=[0, 0, 1])
    assert [chain.on_reset() for _ in range(5)] == [2, 0, 1, 2, 0]


def test_first_mode_is_distributed_as_the_prior():
    prior = np.array([0.1, 0.6, 0.3])
    draws = np.array([ModeChain(3, prior=prior, seed=s).on_reset() for s in range(3000)])
    freq = np.bincount(draws, minlength=3) / draws.size
    # 5 standard errors of a proportion with n = 3000
    assert np.all(np.abs(freq - prior) < 5 * np.sqrt(prior * (1 - prior) / draws.size) + 1e-9)


def _empirical_transitions(modes: np.ndarray, num_modes: int) -> tuple[np.ndarray, np.ndarray]:
    counts = np.zeros((num_modes, num_modes))
    np.add.at(counts, (modes[:-1], modes[1:]), 1)
    rows = counts.sum(1, keepdims=True)
    return counts / rows, rows


def test_reset_transitions_match_transition_matrix_statistically():
    chain = ModeChain(3, transition_matrix=X3, seed=0)
    modes = np.array([chain.on_reset() for _ in range(20000)])
    empirical, rows = _empirical_transitions(modes, 3)
    tolerance = 5 * np.sqrt(X3 * (1 - X3) / rows) + 1e-9
    assert np.all(np.abs(empirical - X3) <= tolerance), (empirical, X3)
    assert empirical[2, 0] == 0.0  # an impossible transition never happens


def test_no_switch_at_reset_keeps_the_first_mode():
    chain = ModeChain(3, transition_matrix=X3, switch_at_reset=False, seed=1)
    first = chain.on_reset()
    assert all(chain.on_reset() == first for _ in range(50))


def test_step_switching_rate_is_prob_times_leaving_probability():
    # Each step draws from X with prob p; the mode changes with prob p * (1 - X[m, m]).
    X = np.array([[0.5, 0.5], [0.5, 0.5]])
    chain = ModeChain(2, transition_matrix=X, switch_at_reset=False, step_switch_prob=0.4, seed=3)
    chain.on_reset()
    modes = np.array([chain.on_step() for _ in range(20000)])
    change_rate = np.mean(modes[1:] != modes[:-1])
    assert abs(change_rate - 0.2) < 5 * np.sqrt(0.2 * 0.8 / modes.size)


def test_on_step_before_reset_raises():
    with pytest.raises(RuntimeError, match="before the first on_reset"):
        ModeChain(2).on_step()


def test_same_seed_gives_same_sequence_and_different_seeds_differ():
    def sequence(seed):
        chain = ModeChain(3, transition_matrix=X3, seed=seed)
        return [chain.on_reset() for _ in range(40)]

    assert sequence(7) == sequence(7)
    assert sequence(7) != sequence(8)


def test_state_dict_resumes_the_exact_sequence():
    chain = ModeChain(3, transition_matrix=X3, step_switch_prob=0.3, seed=11)
    for _ in range(10):
        chain.on_reset()
        chain.on_step()
    state = chain.state_dict()
    expected = [(chain.on_reset(), chain.on_step()) for _ in range(20)]
    other = ModeChain(3, transition_matrix=X3, step_switch_prob=0.3, seed=999)
    other.load_state_dict(state)
    assert [(other.on_reset(), other.on_step()) for _ in range(20)] == expected

"""The robot task's γ: 0.85 per robot macro-action, as the reference discounts, in every preset."""

from __future__ import annotations

import numpy as np
import pytest

from qrainbow_jax.config import REFERENCE_GAMMA_PER_MACRO_ACTION, robot_gamma
from qrainbow_jax.train import make_train_config
from scripts import macro_durations as md


def test_robot_macro_durations_are_the_time_between_a_robots_decisions():
    dur = np.array([2, 3, 1, 4])
    decide = np.array([[1, 1], [1, 0], [0, 1], [1, 0]], bool)
    # robot 0 decides at primitive times 0, 2, 6; robot 1 at 0, 5
    np.testing.assert_array_equal(md.robot_macro_durations(dur, decide), [2, 4, 5])


@pytest.mark.parametrize("policy", ["random", "scripted"])
def test_default_gamma_discounts_a_measured_robot_macro_action_by_the_references_085(policy):
    """The team learner discounts per primitive step; raised to the mean robot macro-action
    measured on the default scenario it gives the reference's 0.85 (README: 0.967 per step)."""
    gamma = make_train_config("qrainbow").learner.gamma
    assert gamma == pytest.approx(0.967)
    dur, decide = md.durations("4L-SmallEmpty", policy, steps=600, seed=0)
    macro = md.robot_macro_durations(dur, decide)
    assert macro.size > 300 and 3.5 < macro.mean() < 6.5
    assert gamma ** macro.mean() == pytest.approx(REFERENCE_GAMMA_PER_MACRO_ACTION, abs=0.02)
    # the joint record is much shorter: 0.85 per step there was ~0.5 per macro-action
    assert 0.85 ** macro.mean() < 0.6


def test_the_baseline_discounts_once_per_macro_action():
    learner = make_train_config("iql_sim").learner
    assert (learner.discount_mode, learner.gamma) == ("per_decision", 0.85)
    assert robot_gamma("duration") == pytest.approx(0.85 ** (1 / 4.9), abs=5e-4)
    with pytest.raises(ValueError, match="'yearly'.*duration.*per_decision"):
        robot_gamma("yearly")


def test_held_self_terms_counts_robots_still_on_their_first_macro_action():
    """Records: robot 1 re-decides after record 0, robot 0 after record 1; durations 1, 2."""
    dur = np.array([1, 2, 1, 1])
    decide = np.array([[1, 1], [0, 1], [1, 0], [1, 1]], bool)
    # 1-step windows at t = 0, 1: robot 0 still busy after record 0 (γ^1), robot 1 after
    # record 1 (γ^2); half the robot terms of each are self-terms
    length, capped, weight = md.held_self_terms(dur, decide, 0.5, 1, until_redecided=False)
    assert (length, capped) == (1, 1.0)
    assert weight == pytest.approx(np.mean([0.5 * 0.5, 0.5 * 0.25]))
    # the macro window from t = 0 runs two records (until robot 0 re-decides): no self-term
    length, capped, weight = md.held_self_terms(dur, decide, 0.5, 2, until_redecided=True)
    assert (length, capped, weight) == (2, 0.0, 0.0)

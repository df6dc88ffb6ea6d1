"""The reference script's seeding: an episode's reset and its actions draw from independent streams."""

import numpy as np
from gymnasium.utils import seeding

from experiments import authors_tasks


def test_reset_and_action_streams_are_independent():
    for episode in (0, 1, 7):
        reset_seed, action_seed = authors_tasks.episode_seeds(0, episode)
        assert reset_seed == episode  # the reset keeps the seeds the reference was always drawn with
        goal_draws = seeding.np_random(reset_seed)[0].uniform(-1, 1, 3)  # reach's goal offset, scaled
        first_action = seeding.np_random(action_seed)[0].uniform(-1, 1, 4)[:3]
        # With one seed for both, gymnasium hands out the same generator and these are equal.
        assert not np.allclose(goal_draws, first_action)
        same_seed = seeding.np_random(reset_seed)[0].uniform(-1, 1, 4)[:3]
        np.testing.assert_array_equal(goal_draws, same_seed)
    assert len({authors_tasks.episode_seeds(0, i)[1] for i in range(100)}) == 100
    assert authors_tasks.episode_seeds(1, 0) != authors_tasks.episode_seeds(0, 0)

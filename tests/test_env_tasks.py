"""Each task's reward condition and termination, on hand-built states around every threshold.

Thresholds are compared in float32: "z >= 0.9" means z >= float32(0.9). The tests put the
goal quantity exactly on float32(threshold) and one float32 step (ulp) either side of it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _env_fixtures import body_id, compiled, kinematics, kinematics_of

F32 = np.float32


def up(x):
    return np.nextafter(F32(x), F32(np.inf))


def down(x):
    return np.nextafter(F32(x), F32(-np.inf))


def qpos_batch(c, rows: list[dict[int, float]]) -> np.ndarray:
    """A batch of qpos: the model's qpos0 with the given entries replaced."""
    q = np.tile(np.asarray(c.env.sys.qpos0, np.float32), (len(rows), 1))
    for i, row in enumerate(rows):
        for j, v in row.items():
            q[i, j] = v
    return q


# -- rewards on hand-built data --------------------------------------------------------------


@pytest.mark.parametrize(
    "name, threshold", [("ant_stand", 0.9), ("humanoid_keep", 0.2), ("humanoid_stand", 1.3)]
)
def test_height_reward_is_one_exactly_at_and_above_threshold(name, threshold):
    c = compiled(name)
    zs = [down(threshold), F32(threshold), up(threshold), threshold - 0.05, threshold + 0.05, 0.0, 5.0]
    expected = [0, 1, 1, 0, 1, 0, 1]
    before = qpos_batch(c, [{} for _ in zs])
    after = qpos_batch(c, [{2: z} for z in zs])
    np.testing.assert_array_equal(c.reward(before, after), expected)


# Gymnasium's walker2d gives its rootz joint ref 1.25, so qpos[1] is the torso height; Brax's
# puts the joint at the torso (1.25 m up) without a reference, so qpos[1] is the height change.
WALKER_OFFSET = {"gymnasium": F32(0.0), "brax": F32(1.25)}
WALKER_MODELS = list(WALKER_OFFSET)


def qpos1_for(height, offset):
    """A walker qpos[1] whose float32 torso height qpos[1] + offset is exactly float32(height)."""
    q = F32(height) - offset
    for _ in range(8):
        if F32(q + offset) == F32(height):
            return q
        q = up(q) if F32(q + offset) < F32(height) else down(q)
    raise AssertionError(height)


@pytest.mark.parametrize("model", WALKER_MODELS)
def test_walker_reward_uses_torso_height_at_threshold(model):
    c, offset = compiled("walker_keep", model=model), WALKER_OFFSET[model]
    assert F32(c.env.torso_height(c.data(np.zeros(9)))) == offset

    heights = [down(1.3), F32(1.3), up(1.3), F32(1.25), F32(1.35)]
    qs = [qpos1_for(h, offset) for h in heights]
    before = qpos_batch(c, [{} for _ in qs])
    after = qpos_batch(c, [{1: q} for q in qs])
    np.testing.assert_array_equal(c.reward(before, after), [0, 1, 1, 0, 1])
    if model == "brax":  # qpos[1] alone (the height *change* in Brax's walker) is not the reward's quantity.
        after = qpos_batch(c, [{1: 1.31}, {1: 0.06}, {1: 0.04}])
        np.testing.assert_array_equal(c.reward(before[:3], after), [1, 1, 0])


@pytest.mark.parametrize("model", WALKER_MODELS)
def test_walker_torso_height_is_the_torso_world_height(model):
    c, offset = compiled("walker_keep", model=model), WALKER_OFFSET[model]
    fwd = kinematics_of(c)
    torso = body_id(c.env, "torso")
    for dz in (-0.4, 0.0, 0.1, 0.5):
        d = fwd(c.data(qpos_batch(c, [{1: 1.25 - offset + dz, 2: 0.3}])[0]))
        assert float(c.env.torso_height(d)) == pytest.approx(float(d.xpos[torso, 2]), abs=1e-6)
        assert float(d.xpos[torso, 2]) == pytest.approx(1.25 + dz, abs=1e-6)


@pytest.mark.parametrize("name, threshold", [("ant_far", 3.0), ("ant_very_far", 4.0)])
def test_distance_reward_at_threshold(name, threshold):
    c = compiled(name)
    r = threshold / np.sqrt(2)
    rows = [
        {0: F32(threshold), 1: 0.0},
        {0: down(threshold), 1: 0.0},
        {0: 0.0, 1: -F32(threshold)},
        {0: -up(threshold), 1: 0.0},
        {0: r * 1.001, 1: r * 1.001},
        {0: r * 0.999, 1: -r * 0.999},
        {0: 0.0, 1: 0.0, 2: threshold + 1.0},  # height does not count
    ]
    expected = [1, 0, 1, 1, 1, 0, 0]
    before = qpos_batch(c, [{} for _ in rows])
    np.testing.assert_array_equal(c.reward(before, qpos_batch(c, rows)), expected)


def test_speed_reward_is_strictly_above_four_in_either_direction():
    c = compiled("ant_speed")
    speeds = np.array([4.0, up(4.0), down(4.0), -4.0, -up(4.0), 4.2, -4.2, 3.8, -3.8, 0.0], np.float32)
    np.testing.assert_array_equal(c.success(jnp.asarray(speeds)), [0, 1, 0, 0, 1, 1, 1, 0, 0, 0])
    # The goal value is the torso's x-displacement over one step divided by dt (0.05 s).
    dt = c.env.dt
    rows_b = [{0: 1.0, 1: 0.0}] * 6
    rows_a = [
        {0: 1.0 + 4.1 * dt, 1: 0.0},
        {0: 1.0 + 3.9 * dt, 1: 0.0},
        {0: 1.0 - 4.1 * dt, 1: 0.0},
        {0: 1.0 - 3.9 * dt, 1: 0.0},
        {0: 1.0 + 3.9 * dt, 1: 1.0},  # a large y-displacement does not count
        {0: 1.0, 1: 0.0, 2: 3.0},
    ]
    np.testing.assert_array_equal(c.reward(qpos_batch(c, rows_b), qpos_batch(c, rows_a)), [1, 0, 1, 0, 0, 0])


def test_ant_torso_position_is_its_centre_of_mass():
    """The speed goal reads qpos[0]: the torso's frame and its centre of mass coincide."""
    c = compiled("ant_speed")
    fwd = kinematics("ant_speed")
    torso = body_id(c.env, "torso")
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = np.asarray(c.env.sys.qpos0, np.float32) + rng.uniform(-0.3, 0.3, 15).astype(np.float32)
        q[3:7] /= np.linalg.norm(q[3:7])
        d = fwd(c.data(q))
        np.testing.assert_allclose(d.xipos[torso], q[:3], atol=1e-6)


# -- rewards and termination on real steps -----------------------------------------------------


def _step_from(c, qpos_changes: dict[int, float], qvel_changes: dict[int, float] | None = None, seed=0):
    state = c.reset(jax.random.PRNGKey(seed))
    q, v = np.array(state.pipeline_state.qpos), np.array(state.pipeline_state.qvel)
    for j, x in qpos_changes.items():
        q[j] = x
    for j, x in (qvel_changes or {}).items():
        v[j] = x
    state = c.state_with(state, q, v)
    return state, c.step(state, jnp.zeros((c.env.action_size,), jnp.float32))


def _spec_reward(name, before, after) -> float:
    qb, qa = np.asarray(before.pipeline_state.qpos), np.asarray(after.pipeline_state.qpos)
    if name == "ant_stand":
        return float(qa[2] >= F32(0.9))
    if name == "ant_speed":
        return float(abs((qa[0] - qb[0]) / 0.05) > 4.0)
    if name == "ant_far":
        return float(np.hypot(qa[0], qa[1]) >= 3.0)
    if name == "ant_very_far":
        return float(np.hypot(qa[0], qa[1]) >= 4.0)
    if name == "walker_keep":
        return float(qa[1] + WALKER_OFFSET["gymnasium"] >= F32(1.3))
    if name == "humanoid_keep":
        return float(qa[2] >= F32(0.2))
    if name == "humanoid_stand":
        return float(qa[2] >= F32(1.3))
    raise KeyError(name)


REAL_STEPS = {
    # task: [(qpos changes, qvel changes, expected reward, expected done)]
    # (The low case starts the torso, a 0.25 m sphere, 0.1 m up: gymnasium's floor pushes it back
    # above the 0.2 m bound within the step, so the ant does not sink through the floor.)
    "ant_stand": [({2: 0.97}, {}, 1, 0), ({2: 0.85}, {}, 0, 0), ({2: 1.3}, {}, 1, 1), ({2: 0.1, 3: 0.0, 4: 1.0}, {}, 0, 0)],
    "ant_speed": [({2: 0.9}, {0: 5.0}, 1, 0), ({2: 0.9}, {0: -5.0}, 1, 0), ({2: 0.9}, {0: 3.0}, 0, 0)],
    "ant_far": [({0: 2.5, 1: 2.5}, {}, 1, 0), ({0: 2.0, 1: 2.0}, {}, 0, 0)],
    "ant_very_far": [({0: -4.2}, {}, 1, 0), ({0: 3.5}, {}, 0, 0)],
    "walker_keep": [({1: 1.35}, {}, 1, 0), ({1: 1.25}, {}, 0, 0), ({1: 0.65}, {}, 0, 1), ({2: 1.2}, {}, 0, 1)],
    "humanoid_keep": [({}, {}, 0, 0), ({2: 0.3}, {}, 1, 0), ({2: 3.0}, {}, 1, 0)],
    "humanoid_stand": [({}, {}, 1, 0), ({2: 1.25}, {}, 0, 0), ({2: 0.5}, {}, 0, 1)],
}


@pytest.mark.parametrize("name", list(REAL_STEPS))
def test_reward_and_done_on_real_steps(name):
    c = compiled(name)
    for qpos_changes, qvel_changes, reward, done in REAL_STEPS[name]:
        before, after = _step_from(c, qpos_changes, qvel_changes)
        case = (qpos_changes, qvel_changes)
        assert float(after.reward) == _spec_reward(name, before, after), case
        assert float(after.reward) == reward, case
        assert float(after.done) == done, case
        assert float(after.info["success"]) == reward
        assert after.reward.dtype == after.done.dtype == jnp.float32


# -- termination on hand-built data ------------------------------------------------------------


def _grid(low, high):
    """Heights on a grid, plus the bounds and one ulp either side of them."""
    edges = [down(low), F32(low), up(low), down(high), F32(high), up(high)]
    return np.concatenate([np.linspace(-1.0, 3.0, 401, dtype=np.float32), np.array(edges, np.float32)])


@pytest.mark.parametrize("name", ["ant_stand", "ant_speed", "ant_far", "ant_very_far"])
def test_ant_terminates_outside_inclusive_height_range_or_non_finite(name):
    c = compiled(name)
    zs = _grid(0.2, 1.0)
    qpos = qpos_batch(c, [{2: z} for z in zs])
    qvel = np.zeros((len(zs), c.env.sys.nv), np.float32)
    expected = ~((zs >= F32(0.2)) & (zs <= F32(1.0)))
    np.testing.assert_array_equal(c.terminated(qpos, qvel), expected)
    assert expected[-6] and not expected[-5] and not expected[-2] and expected[-1]  # bounds are inclusive
    # A healthy height with any non-finite entry terminates.
    q, v = qpos_batch(c, [{2: 0.5}] * 5), np.zeros((5, c.env.sys.nv), np.float32)
    q[0, 7], q[1, 0], v[2, 3], v[3, 13] = np.nan, np.inf, np.nan, -np.inf
    np.testing.assert_array_equal(c.terminated(q, v), [1, 1, 1, 1, 0])


@pytest.mark.parametrize("model", WALKER_MODELS)
def test_walker_terminates_outside_open_height_and_angle_ranges(model):
    c, offset = compiled("walker_keep", model=model), WALKER_OFFSET[model]
    hs = _grid(0.8, 2.0)
    # Torso heights are reached through qpos[1] = height - offset; the bounds and their
    # neighbouring floats exactly.
    q1 = [F32(h) - offset for h in hs[:-6]] + [qpos1_for(h, offset) for h in hs[-6:]]
    qpos = qpos_batch(c, [{1: q} for q in q1])
    heights = np.asarray(jax.vmap(c.env.torso_height)(jax.vmap(c.data)(qpos)))
    np.testing.assert_array_equal(heights[-6:], hs[-6:])
    qvel = np.zeros((len(hs), 9), np.float32)
    expected = ~((heights > F32(0.8)) & (heights < F32(2.0)))
    np.testing.assert_array_equal(c.terminated(qpos, qvel), expected)
    assert expected[-5] and not expected[-4] and not expected[-3] and expected[-2]  # bounds are exclusive

    angles = _grid(-1.0, 1.0)
    qpos = qpos_batch(c, [{2: a} for a in angles])
    np.testing.assert_array_equal(c.terminated(qpos, qvel), ~((angles > F32(-1.0)) & (angles < F32(1.0))))
    for a in (-1.0, 1.0):
        np.testing.assert_array_equal(c.terminated(qpos_batch(c, [{2: a}]), qvel[:1]), [True])
    np.testing.assert_array_equal(c.terminated(qpos_batch(c, [{2: up(-1.0)}, {2: down(1.0)}]), qvel[:2]), [0, 0])


def test_humanoid_stand_terminates_outside_open_height_range():
    c = compiled("humanoid_stand")
    zs = _grid(1.0, 2.0)
    qpos = qpos_batch(c, [{2: z} for z in zs])
    qvel = np.zeros((len(zs), c.env.sys.nv), np.float32)
    expected = ~((zs > F32(1.0)) & (zs < F32(2.0)))
    np.testing.assert_array_equal(c.terminated(qpos, qvel), expected)
    assert expected[-5] and not expected[-4] and not expected[-3] and expected[-2]  # bounds are exclusive


def test_humanoid_keep_never_terminates():
    c = compiled("humanoid_keep")
    zs = np.concatenate([_grid(1.0, 2.0), [np.nan, np.inf, -np.inf, -100.0, 100.0]]).astype(np.float32)
    qpos = qpos_batch(c, [{2: z} for z in zs])
    qvel = np.full((len(zs), c.env.sys.nv), 50.0, np.float32)
    np.testing.assert_array_equal(c.terminated(qpos, qvel), np.zeros(len(zs), bool))

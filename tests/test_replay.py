import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.base import EnvState
from envs.point_robot import PointRobot
from globex_jax import replay
from globex_jax.config import make_config
from globex_jax.replay import Transition
from globex_jax.rollout import make_episode_fn
from globex_jax.trainer import Trainer


def _rows(n, start=1.0):
    v = jnp.arange(n, dtype=jnp.float32) + start
    return Transition(obs=v[:, None].repeat(2, 1), action=v[:, None].repeat(2, 1), reward=v, next_obs=v[:, None].repeat(2, 1),
                      terminal=jnp.zeros(n), prev_context=jnp.zeros((n, 5)), is_first=jnp.zeros(n))


def test_ring_buffer_wraparound_and_evictions():
    buf = replay.empty_buffer(2, 5, 2, 2, 5)
    buf, ev = replay.insert(buf, jnp.int32(1), _rows(3))
    assert int(ev) == 0
    buf, ev = replay.insert(buf, jnp.int32(1), _rows(4, start=10.0))
    assert int(ev) == 2
    np.testing.assert_array_equal(buf.data.reward[1], [12.0, 13.0, 3.0, 10.0, 11.0])
    np.testing.assert_array_equal(buf.count, [0, 7])
    np.testing.assert_array_equal(buf.size(), [0, 5])
    np.testing.assert_array_equal(buf.data.reward[0], 0.0)  # the other task is untouched


def test_sampling_never_returns_unwritten_rows():
    buf = replay.empty_buffer(3, 50, 2, 2, 5)
    buf, _ = replay.insert(buf, jnp.int32(0), _rows(7))
    buf, _ = replay.insert(buf, jnp.int32(2), _rows(1))
    s = replay.sample(buf, jax.random.PRNGKey(0), jnp.array([0, 2, 0, 2]), 4000)
    r = np.asarray(s.reward)
    assert r.min() >= 1.0  # unwritten rows hold reward 0
    assert set(np.unique(r[0])) == set(range(1, 8))  # every written row of task 0 is reachable
    np.testing.assert_array_equal(r[1], 1.0)


def test_context_buffer_replaced_by_last_draw(tiny):
    """After an epoch's collection is written, a drawn task's context buffer holds its last draw's prior data."""
    t, st = tiny.trainer, tiny.state
    s = t.sizes
    prior_rows, per_draw = s.prior_slots * s.H, (s.prior_slots + s.posterior_slots) * s.H
    new = tiny.write(st)
    draws = (np.asarray(new.rl.count) - np.asarray(st.rl.count)) // per_draw
    assert draws.sum() == tiny.cfg.tasks_per_epoch
    for task in range(tiny.cfg.num_train_tasks):
        if draws[task] == 0:  # undrawn tasks keep their context
            np.testing.assert_array_equal(new.ctx.data.obs[task], st.ctx.data.obs[task])
            assert int(new.ctx.count[task]) == int(st.ctx.count[task])
            continue
        start = int(st.rl.count[task]) + (draws[task] - 1) * per_draw
        idx = (start + np.arange(prior_rows)) % t.sizes.rl_capacity
        assert int(new.ctx.count[task]) == prior_rows
        np.testing.assert_array_equal(new.ctx.data.obs[task, :prior_rows], new.rl.data.obs[task, idx])
        np.testing.assert_array_equal(new.ctx.data.reward[task, :prior_rows], new.rl.data.reward[task, idx])


@pytest.mark.parametrize("prior_steps,posterior_steps", [(40, 20), (20, 40)])
def test_collection_with_unequal_prior_and_posterior_slots(prior_steps, posterior_steps):
    """Both collection phases run as passes over max(prior, posterior) slots; each keeps only its own slots.

    Every draw appends its prior rows then its posterior rows to the RL buffer, each slot a whole episode
    (is_first at its start, nowhere else on the point robot), and its context buffer holds the prior rows.
    """
    from conftest import TinySetup

    setup = TinySetup(prior_steps=prior_steps, posterior_steps=posterior_steps, tasks_per_epoch=1)
    t, st = setup.trainer, setup.state
    s = t.sizes
    assert (s.prior_slots, s.posterior_slots) == (prior_steps // s.H, posterior_steps // s.H)
    new = setup.write(st)
    per_draw = (s.prior_slots + s.posterior_slots) * s.H
    assert int(new.env_steps - st.env_steps) == per_draw
    grown = np.asarray(new.rl.count) - np.asarray(st.rl.count)
    (task,) = np.flatnonzero(grown)
    assert grown[task] == per_draw
    idx = (int(st.rl.count[task]) + np.arange(per_draw)) % s.rl_capacity
    rows = jax.tree.map(lambda d: np.asarray(d[task, idx]), new.rl.data)
    starts = np.zeros(per_draw)
    starts[:: s.H] = 1.0
    np.testing.assert_array_equal(rows.is_first, starts)  # whole episodes, no empty slot kept
    assert np.all(rows.reward < 0.0)  # point-robot rewards are -distance: every kept row was simulated
    prior_rows = s.prior_slots * s.H
    assert int(new.ctx.count[task]) == prior_rows
    np.testing.assert_array_equal(new.ctx.data.obs[task, :prior_rows], rows.obs[:prior_rows])
    # the posterior rows are new episodes, not a copy of the prior pass's slots
    assert not np.array_equal(rows.action[prior_rows:prior_rows + s.H], rows.action[:s.H])


class StopAtSeven(PointRobot):
    """A point robot whose episodes terminate every 7 steps, to exercise auto-reset."""

    name = "point-robot"
    can_terminate = True

    def reset(self, key, task):
        s = super().reset(key, task)
        return s.replace(info={"t": jnp.zeros((), jnp.int32)})

    def step(self, state, action, task):
        s = super().step(state, action, task)
        t = state.info["t"] + 1
        return EnvState(obs=s.obs, reward=s.reward, terminated=t >= 7, physics=s.physics, info={"t": t})


def test_predecessors_zero_at_starts_and_after_auto_reset():
    env = StopAtSeven()
    cfg = make_config("point-robot", "globex", "tiny", episode_length=env.episode_length)
    tr = Trainer(cfg, env)
    ep = jax.jit(make_episode_fn(tr.agent, deterministic=False, auto_reset=True))
    params = tr.nets.init(jax.random.PRNGKey(0))
    task = jax.tree.map(lambda x: x[0], env.sample_tasks(jax.random.PRNGKey(1), 2))
    L = cfg.latent_dim
    out = ep(params, task, jax.random.PRNGKey(2), jnp.zeros(L), jnp.ones(L)).transitions
    term = np.asarray(out.terminal) > 0
    np.testing.assert_array_equal(np.flatnonzero(term), [6, 13])  # terminal at the real end only
    starts = {0, 7, 14}
    ctx = np.asarray(replay.transition_context(out, tr.use_next_obs))
    for t in range(env.episode_length):
        if t in starts:
            np.testing.assert_array_equal(out.prev_context[t], 0.0)
            assert float(out.is_first[t]) == 1.0
        else:
            np.testing.assert_array_equal(out.prev_context[t], ctx[t - 1])
            assert float(out.is_first[t]) == 0.0
    # After the reset the robot restarts at the origin: the reset observation (x, y, d) again.
    np.testing.assert_array_equal(out.obs[7, :2], [0.0, 0.0])
    np.testing.assert_array_equal(out.obs[7], out.obs[0])
    assert not term[-1]  # the time limit is not terminal


def test_rl_capacity_covers_six_sigma():
    cap = replay.rl_capacity(2000, 1000, 200, 5, 100)
    # 1000 draws over 100 tasks: mean 10, std ~3.15 -> 29 draws.
    assert cap == 2000 + 29 * 1000


def test_segments_are_consecutive_rows_inside_one_written_slot():
    """sample_segments (the GRU's context batch): every segment is `length` consecutive rows of one episode
    slot of H rows, only written slots are drawn, and every start that keeps a segment inside its slot is
    reachable."""
    H, length = 5, 3
    buf = replay.empty_buffer(2, 4 * H, 2, 2, 5)
    buf = replay.replace(buf, jnp.int32(0), _rows(3 * H, start=0.0))  # task 0: three slots
    buf = replay.replace(buf, jnp.int32(1), _rows(H, start=0.0))  # task 1: one slot
    s = replay.sample_segments(buf, jax.random.PRNGKey(0), jnp.array([0, 1, 0]), 500, length, H)
    r = np.asarray(s.reward).astype(int)  # the row index
    assert r.shape == (3, 500, length)
    np.testing.assert_array_equal(np.diff(r, axis=-1), 1)  # consecutive
    np.testing.assert_array_equal(r[..., 0] // H, r[..., -1] // H)  # inside one slot
    starts = {0: set(r[[0, 2], :, 0].ravel()), 1: set(r[1, :, 0])}
    assert starts[0] == {j * H + o for j in range(3) for o in range(H - length + 1)}
    assert starts[1] == set(range(H - length + 1))
    whole = replay.sample_segments(buf, jax.random.PRNGKey(1), jnp.array([0]), 50, H, H)  # whole slots
    assert set(np.asarray(whole.reward[0, :, 0]).astype(int)) == {0, H, 2 * H}

"""Segments from rollouts: trajectories, fragmenter, pairs, the .npz store, tabular conversion, projection."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlhf.datasets import PreferenceDataset
from rlhf.evaluation import PolicyEvaluator
from rlhf.planning import max_entropy_optimal_policy, value_iteration
from rlhf.policies import TabularPolicy
from rlhf.rollouts import (
    RolloutPreferences,
    RolloutSegments,
    Trajectory,
    collect_pairs,
    collect_trajectories,
    fragment,
    project_policy,
    projected_scaled_return,
    random_pairs,
    same_start_segments,
)


@pytest.fixture(scope="module")
def grid(mdps):
    """``grid(slip=0.0, observation="index" | "one_hot", max_episode_steps=50)``: a ``StateEnv`` on the
    conftest's 4 x 5 gridworld (two pits and a goal, so episodes terminate often)."""
    return mdps.make_grid_env


def check_dynamics(seg: RolloutSegments, env) -> None:
    """Every real transition is possible in the MDP and pays its features; absorbing ones follow SPEC §1."""
    mdp = env.mdp
    s, a, s2 = seg.states[:, :-1], seg.actions, seg.states[:, 1:]
    real = ~seg.absorbing
    assert np.all(mdp.transition_matrix[s[real], a[real], s2[real]] > 0)
    np.testing.assert_array_equal(seg.infos["features"][real], mdp.feature_matrix[s[real], a[real], s2[real]])
    np.testing.assert_allclose(seg.rewards, seg.infos["features"] @ mdp.reward_weights)
    np.testing.assert_array_equal(seg.terminated, real & mdp.terminal_mask[s2])
    assert np.all(mdp.terminal_mask[s[seg.absorbing]]) and np.all(s2[seg.absorbing] == s[seg.absorbing])
    assert np.all(seg.rewards[seg.absorbing] == 0) and np.all(seg.infos["features"][seg.absorbing] == 0)
    np.testing.assert_array_equal(
        seg.observations, env.state_observations(seg.states.ravel()).reshape(seg.observations.shape)
    )


@pytest.mark.parametrize("observation", ["index", "one_hot"])
def test_trajectories_follow_the_env(grid, observation: str) -> None:
    env = grid(observation=observation, max_episode_steps=None)
    trajs = collect_trajectories(env, None, 300, np.random.default_rng(0))
    assert sum(len(t) for t in trajs) == 300
    assert all(t.terminated for t in trajs[:-1]) and not trajs[-1].terminated
    u = env.unwrapped
    for t in trajs:
        assert np.all(u.transition_matrix[t.states[:-1], t.actions, t.states[1:]] > 0)
        np.testing.assert_array_equal(
            t.infos["features"], u.feature_matrix[t.states[:-1], t.actions, t.states[1:]]
        )
        np.testing.assert_array_equal(t.observations, u.state_observations(t.states))
        assert u.terminal_mask[t.states[-1]] == t.terminated
        assert not u.terminal_mask[t.states[:-1]].any()


def test_same_seed_same_bytes_and_vec_env(grid) -> None:
    from stable_baselines3.common.env_util import make_vec_env

    def run(seed: int, vec: bool) -> RolloutSegments:
        rng = np.random.default_rng(seed)
        env = make_vec_env(grid, n_envs=3) if vec else grid(slip=0.3)
        first, second = collect_pairs(env, None, 40, rng, n_steps=300)
        return RolloutSegments.concatenate([first, second])

    for vec in (False, True):
        a, b, c = run(5, vec), run(5, vec), run(6, vec)
        for name in ("observations", "actions", "rewards", "states", "absorbing"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert not np.array_equal(a.states, c.states)
    vec_seg = run(1, True)
    assert vec_seg.metadata["pairing"] == "random"  # a VecEnv cannot be reset into a state
    check_dynamics(vec_seg, grid().unwrapped)


def test_fragments_are_windows_with_absorbing_padding(grid) -> None:
    env = grid(max_episode_steps=None)
    rng = np.random.default_rng(1)
    trajs = collect_trajectories(env, None, 400, rng)
    seg = fragment(trajs, 2000, rng, length=4)
    check_dynamics(seg, env.unwrapped)
    assert 0.1 < seg.has_absorbing().mean() < 0.9
    assert not seg.absorbing[:, 0].any()  # every window starts at a real transition
    # Padding starts right after the terminating transition.
    ended = np.zeros_like(seg.absorbing)
    ended[:, 1:] = np.logical_or.accumulate(seg.terminated, axis=1)[:, :-1]
    np.testing.assert_array_equal(seg.absorbing, ended)
    no_pad = fragment(trajs, 500, rng, length=4, include_absorbing=False)
    assert not no_pad.absorbing.any()
    check_dynamics(no_pad, env.unwrapped)


def test_truncated_episodes_are_never_padded(grid) -> None:
    env = grid(max_episode_steps=2)
    trajs = collect_trajectories(env, None, 400, np.random.default_rng(0))
    assert max(len(t) for t in trajs) == 2
    assert any(t.terminated for t in trajs) and not all(t.terminated for t in trajs)
    # Only the terminated episodes have windows of 3 transitions (padded); the truncated ones none.
    seg = fragment(trajs, 300, np.random.default_rng(0), length=3)
    assert seg.terminated.any(axis=1).all() and seg.absorbing[:, -1].all()
    with pytest.raises(ValueError, match="no window of 3 transitions"):
        fragment(trajs, 5, np.random.default_rng(0), length=3, include_absorbing=False)
    short = fragment(trajs, 50, np.random.default_rng(0), length=2, include_absorbing=False)
    assert not short.absorbing.any()


def test_same_start_pairs(grid) -> None:
    env = grid(slip=0.2, observation="one_hot")
    first, second = collect_pairs(env, None, 300, np.random.default_rng(2), length=3)
    assert first.metadata["pairing"] == second.metadata["pairing"] == "same_start"
    np.testing.assert_array_equal(first.states[:, 0], second.states[:, 0])
    np.testing.assert_array_equal(first.observations[:, 0], second.observations[:, 0])
    assert (first.states != second.states).any(axis=1).mean() > 0.5  # the rest differs
    for seg in (first, second):
        assert np.all(seg.absorbing[:, 1:] == np.logical_or.accumulate(seg.terminated, axis=1)[:, :-1])
        assert np.all(seg.rewards[seg.absorbing] == 0)
    rand_first, rand_second = collect_pairs(env, None, 100, np.random.default_rng(2), pairing="random")
    assert rand_first.metadata["pairing"] == "random"
    assert (rand_first.states[:, 0] != rand_second.states[:, 0]).any()


def test_same_start_needs_a_start_state_env(grid, mdps) -> None:
    from stable_baselines3.common.env_util import make_vec_env

    with pytest.raises(ValueError, match=r"same-start pairs need a gymnasium\.Env whose unwrapped env"):
        collect_pairs(make_vec_env(grid, n_envs=2), None, 10, np.random.default_rng(0), pairing="same_start")
    plain = mdps.TabularEnv(mdps.grid_mdp(), max_episode_steps=50)  # no start_state_options, no info["state"]
    first, _ = collect_pairs(plain, None, 20, np.random.default_rng(0))
    assert first.metadata["pairing"] == "random" and first.states is None
    cart = gym.make("CartPole-v1")
    first, _ = collect_pairs(cart, None, 20, np.random.default_rng(0))  # auto: random
    assert first.metadata["pairing"] == "random" and first.states is None and first.observation_shape == (4,)
    with pytest.raises(ValueError, match=r"same-start pairs need a gymnasium\.Env"):
        same_start_segments(cart, None, first, np.random.default_rng(0))
    with pytest.raises(ValueError, match="no tabular states"):
        first.to_segments()
    with pytest.raises(ValueError, match="pairing: expected one of"):
        collect_pairs(cart, None, 2, np.random.default_rng(0), pairing="same")  # type: ignore[arg-type]


def test_random_pairs_never_pair_a_segment_with_itself() -> None:
    i, j = random_pairs(5, 4000, np.random.default_rng(0))
    assert np.all(i != j)
    counts = np.zeros((5, 5))
    np.add.at(counts, (i, j), 1)
    off = counts[~np.eye(5, dtype=bool)]
    assert off.min() > 120 and off.max() < 280  # 20 ordered pairs, 200 expected each
    with pytest.raises(ValueError, match="n_segments: expected an integer >= 2"):
        random_pairs(1, 3, np.random.default_rng(0))


def test_policies_with_the_sb3_predict_contract(grid) -> None:
    from stable_baselines3 import PPO

    env = grid()
    u = env.unwrapped
    vi = value_iteration(u.transition_matrix, u.reward_matrix, u.terminal_mask, 0.999)
    greedy = TabularPolicy(max_entropy_optimal_policy(vi.q_values))
    trajs = collect_trajectories(env, greedy, 200, np.random.default_rng(0))
    best = greedy.deterministic_actions()
    for t in trajs:
        np.testing.assert_array_equal(t.actions, best[t.states[:-1]])
    noisy = collect_trajectories(env, greedy, 500, np.random.default_rng(0), epsilon=0.5)
    acts = np.concatenate([t.actions for t in noisy])
    sts = np.concatenate([t.states[:-1] for t in noisy])
    assert 0.2 < np.mean(acts != best[sts]) < 0.5  # ε/2 ... ε of the actions differ from greedy
    one_hot = grid(observation="one_hot")
    model = PPO("MlpPolicy", one_hot, n_steps=64, batch_size=32, seed=0, device="cpu")
    seg = fragment(
        collect_trajectories(one_hot, model, 100, np.random.default_rng(0)), 10, np.random.default_rng(1)
    )
    assert seg.observation_shape == (20,)

    class Bad:
        def predict(self, observation, state=None, episode_start=None, deterministic=False):
            return np.array([7]), state

    with pytest.raises(ValueError, match=r"policy.predict: action outside 0..3"):
        collect_trajectories(env, Bad(), 5, np.random.default_rng(0))
    with pytest.raises(TypeError, match="policy: expected None"):
        collect_trajectories(env, object(), 5, np.random.default_rng(0))  # type: ignore[arg-type]


def test_unsupported_spaces_get_one_clear_line(grid) -> None:
    with pytest.raises(ValueError, match="action space: segments from rollouts need Discrete"):
        collect_trajectories(gym.make("Pendulum-v1"), None, 5, np.random.default_rng(0))

    class Binary(gym.Env):
        observation_space = gym.spaces.MultiBinary(3)
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(ValueError, match="observation space: expected Box or Discrete, got MultiBinary"):
        collect_trajectories(Binary(), None, 5, np.random.default_rng(0))
    with pytest.raises(TypeError, match=r"rng: expected a numpy\.random\.Generator"):
        collect_trajectories(grid(), None, 5, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_steps: expected an integer >= 1"):
        collect_trajectories(grid(), None, 0, np.random.default_rng(0))


def test_tabular_conversion_and_preferences_round_trip(grid, tmp_path: Path) -> None:
    env = grid()
    first, second = collect_pairs(env, None, 50, np.random.default_rng(3))
    tab = first.to_segments()
    np.testing.assert_array_equal(tab.states, first.states)
    np.testing.assert_array_equal(tab.absorbing_mask(env.unwrapped.terminal_mask), first.absorbing)
    labels = np.where(
        first.returns() > second.returns(), 1.0, np.where(first.returns() < second.returns(), 0.0, 0.5)
    )
    prefs = RolloutPreferences(first, second, labels, {"teacher": "partial_return"})
    path = tmp_path / "prefs.npz"
    prefs.save(path)
    back = RolloutPreferences.load(path)
    np.testing.assert_array_equal(back.labels, labels)
    for a, b in ((back.first, first), (back.second, second)):
        for name in ("observations", "actions", "rewards", "terminated", "absorbing", "states"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(a.infos["features"], b.infos["features"])
    assert back.metadata == {"teacher": "partial_return"}
    ds = back.to_preference_dataset()
    assert isinstance(ds, PreferenceDataset) and len(ds) == 50
    first.save(tmp_path / "seg.npz")
    assert RolloutSegments.load(tmp_path / "seg.npz").metadata == first.metadata
    with pytest.raises(ValueError, match="holds array\\(\\['preferences'\\]"):
        RolloutSegments.load(path)


def test_segment_invariants_are_checked() -> None:
    obs = np.zeros((1, 3), dtype=np.int64)
    ok = dict(
        observations=obs,
        actions=np.zeros((1, 2), np.int64),
        rewards=np.zeros((1, 2)),
        terminated=np.array([[True, False]]),
        absorbing=np.array([[False, True]]),
        n_actions=2,
    )
    RolloutSegments(**ok)
    cases = [
        ({"absorbing": np.array([[False, False]])}, "follows a termination but is not marked absorbing"),
        ({"rewards": np.array([[0.0, 1.0]])}, "absorbing transitions must have zero reward"),
        ({"actions": np.array([[0, 2]])}, r"actions must be integers in 0..1"),
        ({"observations": np.array([[0, 0, 1]])}, "keep the observation unchanged"),
        ({"terminated": np.array([[1, 0]])}, "terminated must be boolean"),
        ({"observations": np.zeros((1, 2))}, r"observations must be \(1, 3, ...\)"),
        ({"infos": {"features": np.ones((1, 2, 3))}}, "must be zero on absorbing transitions"),
        ({"states": np.array([[0, 1, 2]])}, "must stay in their \\(terminal\\) state"),
        ({"metadata": {"x": object()}}, "metadata must be JSON-serialisable"),
    ]
    for change, message in cases:
        with pytest.raises(ValueError, match=message):
            RolloutSegments(**{**ok, **change})
    seg = RolloutSegments(**ok)
    assert not seg.actions.flags.writeable and not seg.observations.flags.writeable


def _npz(path: Path, **arrays) -> Path:
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def test_hostile_files_are_one_clear_error(grid, tmp_path: Path) -> None:
    first, _ = collect_pairs(grid(), None, 4, np.random.default_rng(0))
    good = tmp_path / "good.npz"
    first.save(good)
    arrays = dict(np.load(good))
    lying = tmp_path / "lying.npz"
    with zipfile.ZipFile(lying, "w") as zf:  # a header claiming 2**37 floats over a few bytes
        header = np.lib.format.header_data_from_array_1_0(np.zeros(1))
        header["shape"] = (2**37,)
        with zf.open("labels.npy", "w") as f:
            np.lib.format.write_array_header_1_0(f, header)
            f.write(b"\0" * 8)
    raw = tmp_path / "raw.npz"
    with zipfile.ZipFile(raw, "w") as zf:
        zf.writestr("x.npy", b"not an npy header")
    deep = "[" * 100_000 + "]" * 100_000
    cases = {
        "text": (tmp_path / "t.npz", "not an .npz archive"),
        "truncated": (tmp_path / "tr.npz", "corrupt or truncated"),
        "pickle": (_npz(tmp_path / "p.npz", x=np.array([{"a": 1}], dtype=object)), "pickled objects"),
        "lying header": (
            lying,
            r"member 'labels\.npy': truncated \.npy data \(the header declares 1,099,511,627,776 bytes, it holds 8\)",
        ),
        "raw member": (raw, r"member 'x\.npy': not a \.npy file \(expected the magic"),
        "no version": (_npz(tmp_path / "v.npz", x=np.zeros(2)), "missing key 'format_version'"),
        "future version": (
            _npz(tmp_path / "f.npz", **{**arrays, "format_version": np.array(9)}),
            "unsupported format_version 9",
        ),
        "missing key": (
            _npz(tmp_path / "m.npz", **{k: v for k, v in arrays.items() if k != "rewards"}),
            r"missing keys \['rewards'\]",
        ),
        "deep metadata": (
            _npz(tmp_path / "d.npz", **{**arrays, "metadata": np.array([deep])}),
            "metadata: JSON nested 100000 levels deep, more than the limit of 64",
        ),
        "broken invariant": (
            _npz(tmp_path / "b.npz", **{**arrays, "rewards": arrays["rewards"] + np.inf}),
            "rewards contain NaN",
        ),
    }
    (tmp_path / "t.npz").write_text("hello")
    (tmp_path / "tr.npz").write_bytes(good.read_bytes()[:200])
    for name, (path, message) in cases.items():
        with pytest.raises(ValueError, match=message) as info:
            RolloutSegments.load(path)
        assert str(path) in str(info.value), name
    with pytest.raises(
        ValueError, match=r"more than the \d+ bytes left of the 10-byte limit of all arrays together"
    ):
        RolloutSegments.load(good, max_bytes=10)
    with pytest.raises(FileNotFoundError):
        RolloutSegments.load(tmp_path / "nothing.npz")
    assert json.loads(str(arrays["metadata"][0]))["pairing"] == "same_start"


class OneHotPolicy:
    """Reads the state back from a one-hot observation and acts by a state table."""

    def __init__(self, actions: np.ndarray) -> None:
        self.actions = actions

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        obs = np.asarray(observation)
        return self.actions[np.argmax(obs.reshape(-1, obs.shape[-1]), axis=1)], state


def test_projection_evaluates_a_neural_style_policy_exactly(grid) -> None:
    env = grid(observation="one_hot")
    u = env.unwrapped
    ev = PolicyEvaluator.from_mdp(u)
    best = np.argmax(ev.optimal.q_values, axis=1)
    policy = OneHotPolicy(best)
    table = project_policy(policy, u, 4, n_states=20, batch_size=7)
    np.testing.assert_array_equal(table, np.eye(4)[best])
    assert projected_scaled_return(policy, env, evaluator=ev) == pytest.approx(1.0)
    worst = OneHotPolicy(np.argmin(ev.optimal.q_values, axis=1))
    assert projected_scaled_return(worst, env) < 0
    np.testing.assert_array_equal(project_policy(policy, u.state_observations(), 4), table)
    with pytest.raises(ValueError, match="pass n_states with an env"):
        project_policy(policy, u, 4)
    with pytest.raises(ValueError, match="gives no state_observations"):
        projected_scaled_return(policy, gym.make("CartPole-v1"))


def test_trajectory_shapes_are_checked() -> None:
    with pytest.raises(ValueError, match="Trajectory: expected observations"):
        Trajectory(np.zeros(3), np.zeros(3, np.int64), np.zeros(3), True, 2)
    with pytest.raises(ValueError, match="non-empty sequence of Trajectory"):
        fragment([], 3, np.random.default_rng(0))


@settings(max_examples=60, deadline=None)
@given(
    lengths=st.lists(st.integers(1, 9), min_size=1, max_size=6),
    ends=st.lists(st.booleans(), min_size=6, max_size=6),
    length=st.integers(1, 5),
    include_absorbing=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_fragments_are_exact_windows(lengths, ends, length, include_absorbing, seed) -> None:
    """Observation ``1000 · episode + step`` tells every window apart: each segment is a contiguous
    window of one episode, padded with its terminal observation only after a termination."""
    trajs = [
        Trajectory(
            1000.0 * k + np.arange(t + 1, dtype=np.float32)[:, None],
            np.zeros(t, np.int64),
            np.ones(t),
            ends[k],
            3,
        )
        for k, t in enumerate(lengths)
    ]
    fits = any((ends[k] and include_absorbing) or t >= length for k, t in enumerate(lengths))
    if not fits:
        with pytest.raises(ValueError, match="no window"):
            fragment(
                trajs, 10, np.random.default_rng(seed), length=length, include_absorbing=include_absorbing
            )
        return
    seg = fragment(trajs, 50, np.random.default_rng(seed), length=length, include_absorbing=include_absorbing)
    obs = seg.observations[..., 0].astype(np.int64)
    k, t0 = np.divmod(obs[:, 0], 1000)
    t_len = np.asarray(lengths)[k]
    assert np.all(t0 < t_len)
    np.testing.assert_array_equal(
        obs, 1000 * k[:, None] + np.minimum(t0[:, None] + np.arange(length + 1), t_len[:, None])
    )
    real = t0[:, None] + np.arange(length) < t_len[:, None]
    np.testing.assert_array_equal(seg.absorbing, ~real)
    assert np.all(np.asarray(ends)[k][seg.absorbing.any(axis=1)])  # padding only after a termination
    np.testing.assert_array_equal(seg.rewards, real.astype(float))
    np.testing.assert_array_equal(seg.terminated.any(axis=1), np.asarray(ends)[k] & (t0 + length >= t_len))

"""Small hand-made MDPs (plain arrays) and a Gymnasium env over them, shared by the ``rlhf`` tests.

``rlhf`` never imports a concrete domain, and neither do its tests (the delivery-grid importer and
board heatmaps are tested with the delivery package's own tests). Every builder is a pure
function of its seed. Use them through the ``mdps`` fixture: ``mdps.random_mdp(3)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from numpy.typing import NDArray


@dataclass(frozen=True)
class TinyMDP:
    """A tabular MDP of plain arrays (meets ``rlhf.types.TabularMDP`` and ``RewardWeights``)."""

    transition_matrix: NDArray[np.float64]
    feature_matrix: NDArray[np.float64]
    terminal_mask: NDArray[np.bool_]
    initial_state_dist: NDArray[np.float64]
    reward_weights: NDArray[np.float64]

    @property
    def expected_features(self) -> NDArray[np.float64]:
        return np.einsum("sat,satk->sak", self.transition_matrix, self.feature_matrix)

    @property
    def reward_matrix(self) -> NDArray[np.float64]:
        return self.expected_features @ self.reward_weights

    @property
    def n_states(self) -> int:
        return int(self.terminal_mask.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.transition_matrix.shape[1])


def random_mdp(seed: int, n_states: int = 7, n_actions: int = 3, n_features: int = 4) -> TinyMDP:
    """A random stochastic MDP with 2 terminal states; φ(s, a, s') random, zero from terminals."""
    rng = np.random.default_rng(seed)
    p = rng.random((n_states, n_actions, n_states)) ** 3
    term = np.zeros(n_states, dtype=bool)
    term[-2:] = True
    p[term] = 0.0
    for s in np.flatnonzero(term):
        p[s, :, s] = 1.0
    p /= p.sum(axis=2, keepdims=True)
    fm = rng.normal(size=(n_states, n_actions, n_states, n_features))
    fm[term] = 0.0
    d0 = (~term).astype(float) / (~term).sum()
    return TinyMDP(p, fm, term, d0, rng.normal(size=n_features))


def chain_mdp(
    seed: int, n_states: int = 6, n_actions: int = 3, n_features: int = 3, deterministic: bool = True
) -> TinyMDP:
    """States 0..S-2 non-terminal, S-1 terminal. Action 0 walks the chain s -> s+1 so every state can
    terminate; other actions go anywhere. Non-terminal transitions cost ≥ 1 (feature 0 = step cost), so V*
    is finite at γ = 1; entering the terminal pays a random bonus (feature 1)."""
    rng = np.random.default_rng(seed)
    s, a, k = n_states, n_actions, n_features
    p = np.zeros((s, a, s))
    for i in range(s - 1):
        p[i, 0, i + 1] = 1.0
        for j in range(1, a):
            if deterministic:
                p[i, j, rng.integers(s)] = 1.0
            else:
                p[i, j] = rng.dirichlet(np.ones(s) * 0.5)
    p[s - 1, :, s - 1] = 1.0
    phi = np.zeros((s, a, s, k))
    phi[..., 0] = 1.0  # gas
    phi[:, :, s - 1, 1] = 1.0  # entering the terminal
    if k > 2:
        phi[..., 2:] = rng.integers(0, 3, (s, a, s, k - 2))
    phi[s - 1] = 0.0  # absorbing: zero features
    phi *= (p > 0)[..., None]
    w = np.concatenate([[-1.0, float(rng.integers(-5, 20))], -rng.integers(0, 3, k - 2).astype(float)])
    term = np.zeros(s, dtype=bool)
    term[s - 1] = True
    d0 = (~term).astype(float) / (~term).sum()
    return TinyMDP(p, phi, term, d0, w)


def random_arrays(
    seed: int, n_states: int, n_actions: int, dense_terminals: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.float64]]:
    """``(P, R, terminal_mask, policy)``: a random stochastic MDP with some deterministic moves."""
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(n_states, 0.3), size=(n_states, n_actions))
    det = rng.random((n_states, n_actions)) < 0.3
    targets = rng.integers(n_states, size=(n_states, n_actions))
    p[det] = np.eye(n_states)[targets[det]]
    term = rng.random(n_states) < (0.5 if dense_terminals else 0.25)
    term[0] = False
    p[term] = np.eye(n_states)[np.flatnonzero(term)][:, None, :]
    r = rng.normal(size=(n_states, n_actions)) * 3
    pi = rng.dirichlet(np.ones(n_actions), size=n_states)
    return p, r, term, pi


#: Grid moves of :func:`grid_mdp`: up, down, left, right as (d_row, d_col).
GRID_MOVES = np.array([(-1, 0), (1, 0), (0, -1), (0, 1)])

#: Cell letters of :func:`grid_mdp`: ``.`` free, ``G`` goal (terminal), ``X`` pit (terminal), ``c`` coin,
#: ``#`` wall.
GRID_FEATURES = ("step", "goal", "pit", "coin")


def grid_mdp(
    rows: tuple[str, ...] = ("...c.", ".#.X.", "..c..", "X...G"),
    weights: tuple[float, ...] = (-1.0, 10.0, -10.0, 1.0),
    slip: float = 0.0,
) -> TinyMDP:
    """A gridworld (actions up, down, left, right): a move into a free cell pays ``step`` (+ ``coin``
    on a coin cell); entering ``G`` pays ``goal``, ``X`` pays ``pit`` (both terminal); moving off the
    grid or into a wall ``#`` stays put and pays ``step``. With ``slip`` the intended move happens with
    probability ``1 − slip``, each other one with ``slip / 3``. Features ``(step, goal, pit, coin)``;
    φ depends on ``(s, s')`` only; D0 uniform over the free non-terminal cells."""
    h, w = len(rows), len(rows[0])
    kinds = np.array([list(r) for r in rows]).ravel()
    n = h * w
    term = np.isin(kinds, ["G", "X"])
    wall = kinds == "#"
    target = np.zeros((n, 4), dtype=np.int64)
    for s in range(n):
        r, c = divmod(s, w)
        for a, (dr, dc) in enumerate(GRID_MOVES):
            r2, c2 = r + dr, c + dc
            inside = 0 <= r2 < h and 0 <= c2 < w and not wall[r2 * w + c2]
            target[s, a] = s if term[s] or not inside else r2 * w + c2
    enter = np.zeros((n, n, 4))  # φ(s, s')
    for s in range(n):
        for s2 in set(target[s]):
            if term[s]:
                continue
            if s2 != s and kinds[s2] == "G":
                enter[s, s2, 1] = 1.0
            elif s2 != s and kinds[s2] == "X":
                enter[s, s2, 2] = 1.0
            else:
                enter[s, s2, 0] = 1.0
                enter[s, s2, 3] = float(s2 != s and kinds[s2] == "c")
    det = np.zeros((n, 4, n))
    det[np.arange(n)[:, None], np.arange(4)[None, :], target] = 1.0
    p = (1.0 - slip) * det + slip / 3.0 * (det.sum(axis=1, keepdims=True) - det)
    p[term] = det[term]
    phi = enter[:, None, :, :] * (p > 0)[..., None]
    start = ~term & ~wall
    return TinyMDP(p, phi, term, start / start.sum(), np.asarray(weights, dtype=np.float64))


class TabularEnv(gym.Env[int, int]):
    """A Gymnasium env that samples a :class:`TinyMDP`: ``Discrete`` states and actions, the true reward
    ``φ(s, a, s')ᵀ w``, ``info["features"]``; episodes end on entering a terminal state (or are
    truncated after ``max_episode_steps``); ``reset(options={"start_state": s})`` starts in ``s``."""

    def __init__(self, mdp: TinyMDP, max_episode_steps: int | None = None) -> None:
        self.mdp = mdp
        self.observation_space = gym.spaces.Discrete(mdp.n_states)
        self.action_space = gym.spaces.Discrete(mdp.n_actions)
        self.max_episode_steps = max_episode_steps
        self._state = 0
        self._t = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        super().reset(seed=seed)
        d0 = self.mdp.initial_state_dist
        start = (options or {}).get("start_state")
        self._state = int(self.np_random.choice(d0.size, p=d0)) if start is None else int(start)
        self._t = 0
        return self._state, {}

    def step(self, action: int) -> tuple[int, float, bool, bool, dict[str, Any]]:
        s = self._state
        p = self.mdp.transition_matrix[s, int(action)]
        s2 = int(self.np_random.choice(p.size, p=p))
        phi = self.mdp.feature_matrix[s, int(action), s2]
        self._state, self._t = s2, self._t + 1
        truncated = self.max_episode_steps is not None and self._t >= self.max_episode_steps
        return (
            s2,
            float(phi @ self.mdp.reward_weights),
            bool(self.mdp.terminal_mask[s2]),
            truncated,
            {"features": phi.copy()},
        )


class StateEnv(TabularEnv):
    """A :class:`TabularEnv` with what the rollout layer can use when an env offers it: ``info["state"]``
    on reset and step, ``start_state_options(s)`` (``rlhf.rollouts.StartStateEnv``),
    ``state_observations(states)`` (``rlhf.rollouts.TabularObservations``) and the MDP's arrays as
    attributes (so ``PolicyEvaluator.from_mdp(env.unwrapped)`` works).

    Observations: ``"index"`` (``Discrete(S)``) or ``"one_hot"`` (``Box`` float32 ``(S,)``)."""

    def __init__(
        self, mdp: TinyMDP, max_episode_steps: int | None = None, observation: str = "index"
    ) -> None:
        super().__init__(mdp, max_episode_steps)
        if observation not in ("index", "one_hot"):
            raise ValueError(f"observation: expected 'index' or 'one_hot', got {observation!r}")
        self.observation = observation
        if observation == "one_hot":
            self.observation_space = gym.spaces.Box(0.0, 1.0, (mdp.n_states,), np.float32)  # type: ignore[assignment]

    def state_observations(self, states: NDArray[np.integer] | None = None) -> NDArray[Any]:
        idx = np.arange(self.mdp.n_states) if states is None else np.asarray(states, dtype=np.int64)
        return idx if self.observation == "index" else np.eye(self.mdp.n_states, dtype=np.float32)[idx]

    def start_state_options(self, state: int) -> dict[str, Any]:
        return {"start_state": int(state)}

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        s, _ = super().reset(seed=seed, options=options)
        return self.state_observations(np.array(s))[()], {"state": s}

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        s2, reward, terminated, truncated, info = super().step(action)
        return self.state_observations(np.array(s2))[()], reward, terminated, truncated, {**info, "state": s2}

    transition_matrix = property(lambda self: self.mdp.transition_matrix)
    feature_matrix = property(lambda self: self.mdp.feature_matrix)
    terminal_mask = property(lambda self: self.mdp.terminal_mask)
    initial_state_dist = property(lambda self: self.mdp.initial_state_dist)
    reward_weights = property(lambda self: self.mdp.reward_weights)
    reward_matrix = property(lambda self: self.mdp.reward_matrix)


#: A registered id of a :class:`StateEnv` on :func:`grid_mdp` (for code that takes an env id, e.g.
#: ``train_dqn_oracle``); keyword arguments ``slip``, ``observation``, ``max_episode_steps``.
GRID_ENV_ID = "rlhf_tests/Grid-v0"


def make_grid_env(
    slip: float = 0.0, observation: str = "index", max_episode_steps: int | None = 50
) -> StateEnv:
    return StateEnv(grid_mdp(slip=slip), max_episode_steps, observation)


if GRID_ENV_ID not in gym.registry:
    gym.register(GRID_ENV_ID, entry_point=make_grid_env, disable_env_checker=True)


def policy_set(mdp: Any, n_policies: int, seed: int = 0) -> Any:
    """``generate_policy_set`` of ``mdp`` (anything ``as_tabular_mdp`` takes) for its own reward weights,
    drawn from ``default_rng(seed)``."""
    from rlhf.successor_features import generate_policy_set
    from rlhf.types import as_tabular_mdp

    a = as_tabular_mdp(mdp)
    return generate_policy_set(
        a.transition, a.expected_features, a.terminal_mask, a.reward_weights,
        np.random.default_rng(seed), n_policies=n_policies,
    )  # fmt: skip


def learner(kind: str, mdp: Any, policy_set: Any, **kw: Any) -> Any:
    """A learner of ``kind`` on ``mdp`` (CPU unless ``device`` is given): ``pr_reward``, ``pr_tabular``,
    ``advantage``, ``regret_sf_reward`` / ``regret_sf_tabular`` (over ``policy_set``),
    ``regret_exact_reward`` / ``regret_exact_tabular``."""
    from rlhf.learners import AdvantageLearner, ExactRegretLearner, PartialReturnLearner, RegretLearner

    kw.setdefault("device", "cpu")
    if kind == "pr_reward":
        return PartialReturnLearner(mdp, features="reward", **kw)
    if kind == "pr_tabular":
        return PartialReturnLearner(mdp, features="tabular", **kw)
    if kind == "advantage":
        return AdvantageLearner(mdp, **kw)
    if kind == "regret_sf_reward":
        return RegretLearner(mdp, features="reward", policy_set=policy_set, **kw)
    if kind == "regret_sf_tabular":
        return RegretLearner(mdp, features="tabular", policy_set=policy_set, **kw)
    if kind == "regret_exact_reward":
        return ExactRegretLearner(mdp, features="reward", **kw)
    if kind == "regret_exact_tabular":
        return ExactRegretLearner(mdp, features="tabular", **kw)
    raise AssertionError(kind)


@pytest.fixture(scope="session")
def mdps() -> SimpleNamespace:
    """The builders: ``random_mdp``, ``chain_mdp``, ``random_arrays``, ``grid_mdp``, ``TabularEnv``,
    ``StateEnv``, ``make_grid_env`` (registered as ``GRID_ENV_ID``), ``TinyMDP``, ``policy_set``, ``learner``."""
    return SimpleNamespace(
        TinyMDP=TinyMDP,
        random_mdp=random_mdp,
        chain_mdp=chain_mdp,
        random_arrays=random_arrays,
        grid_mdp=grid_mdp,
        TabularEnv=TabularEnv,
        StateEnv=StateEnv,
        make_grid_env=make_grid_env,
        GRID_ENV_ID=GRID_ENV_ID,
        GRID_MOVES=GRID_MOVES,
        policy_set=policy_set,
        learner=learner,
    )

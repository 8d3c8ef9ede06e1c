"""Saving and loading the neural learners (rlhf.learners.neural, rlhf.persistence): round trips give the
same predictions, greedy actions and continued training; hostile or mismatched folders are one clear
ValueError naming the file."""

from __future__ import annotations

import io
import json
import pickle
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from rlhf.learners.neural import (
    NEURAL_FORMAT_VERSION,
    GreedyActionPolicy,
    NeuralAdvantageLearner,
    NeuralLearner,
    NeuralRegretLearner,
    NeuralRewardLearner,
)
from rlhf.persistence import space_config, space_from_config
from rlhf.rollouts import collect_pairs
from rlhf.teachers import RegretTeacher, TabularAdvantageOracle, label_pairs

sys.path.insert(0, str(Path(__file__).parent))
from neural_envs import Corridor, Grid

FAST = {"device": "cpu", "num_threads": 1, "n_epochs": 4}


@pytest.fixture(scope="module")
def grid():  # type: ignore[no-untyped-def]
    env = Grid()
    first, second = collect_pairs(env, None, 300, np.random.default_rng(0))
    prefs = label_pairs(first, second, RegretTeacher(oracle=TabularAdvantageOracle(env.optimal_advantages())))
    return env, prefs


def _observations(env: gym.Env, n: int = 64) -> np.ndarray:
    return np.stack([env.observation_space.sample() for _ in range(n)])


LEARNERS = [
    (NeuralRewardLearner, {}),
    (NeuralAdvantageLearner, {"fourier_features": 2}),
    (NeuralRegretLearner, {"gamma": 0.9, "temperature": 0.1, "consistency_weight": 0.5}),
    (NeuralAdvantageLearner, {"n_members": 3, "hidden_sizes": (16, 8)}),
    (NeuralRegretLearner, {"n_members": 2, "gamma": 0.95}),
]


@pytest.mark.parametrize(("cls", "kw"), LEARNERS, ids=lambda x: getattr(x, "__name__", str(x)))
def test_round_trip_same_predictions_and_same_continued_training(grid, tmp_path, cls, kw) -> None:  # type: ignore[no-untyped-def]
    env, prefs = grid
    env.observation_space.seed(1)
    obs = _observations(env)
    learner = cls(env.observation_space, env.action_space, seed=3, **FAST, **kw).learn(prefs)
    learner.save(tmp_path / "m")
    loaded = NeuralLearner.load(tmp_path / "m", device="cpu")
    assert type(loaded) is cls
    np.testing.assert_array_equal(loaded.action_values(obs), learner.action_values(obs))
    np.testing.assert_array_equal(loaded.action_value_std(obs), learner.action_value_std(obs))
    np.testing.assert_array_equal(loaded.predict_proba(prefs), learner.predict_proba(prefs))
    if isinstance(learner, NeuralRegretLearner):
        np.testing.assert_array_equal(loaded.q_values(obs), learner.q_values(obs))
        assert (loaded.gamma, loaded.temperature, loaded.consistency_weight) == (
            learner.gamma,
            learner.temperature,
            learner.consistency_weight,
        )
    assert loaded.history_ == learner.history_ and loaded.epochs_done_ == learner.epochs_done_
    assert loaded.best_val_loss_ == learner.best_val_loss_ and loaded.num_timesteps == learner.num_timesteps
    # the generator's state travels too: training on from the file draws what training on in memory does
    learner.learn(prefs)
    loaded.learn(prefs)
    np.testing.assert_array_equal(loaded.action_values(obs), learner.action_values(obs))


def test_greedy_policy_after_load_takes_the_same_actions(grid, tmp_path) -> None:  # type: ignore[no-untyped-def]
    env, prefs = grid
    learner = NeuralAdvantageLearner(env.observation_space, env.action_space, **FAST).learn(prefs)
    learner.save(tmp_path / "adv")
    obs = env.state_observations()
    before, _ = learner.greedy_policy().predict(obs)
    for policy in (
        GreedyActionPolicy.load(tmp_path / "adv"),
        NeuralAdvantageLearner.load(tmp_path / "adv").greedy_policy(),
    ):
        after, _ = policy.predict(obs)
        np.testing.assert_array_equal(after, before)
        assert policy.predict(obs[0])[0].shape == ()


def test_discrete_observations_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    env = Corridor(discrete=True)
    first, second = collect_pairs(env, None, 100, np.random.default_rng(0))
    table = np.zeros((env.n, 2))
    prefs = label_pairs(first, second, RegretTeacher(oracle=TabularAdvantageOracle(table)))
    learner = NeuralRegretLearner(env.observation_space, env.action_space, **FAST).learn(prefs)
    learner.save(tmp_path / "m")
    loaded = NeuralRegretLearner.load(tmp_path / "m")
    assert loaded.observation_space == env.observation_space and loaded.action_space == env.action_space
    obs = np.arange(env.n)
    np.testing.assert_array_equal(loaded.action_values(obs), learner.action_values(obs))


def test_saving_again_replaces_and_a_foreign_folder_is_refused(grid, tmp_path) -> None:  # type: ignore[no-untyped-def]
    env, prefs = grid
    learner = NeuralRewardLearner(env.observation_space, env.action_space, **FAST)
    learner.save(tmp_path / "m")
    learner.learn(prefs).save(tmp_path / "m")  # an earlier save is replaced
    assert NeuralLearner.load(tmp_path / "m").epochs_done_ == learner.epochs_done_
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds no saved object"):
        learner.save(tmp_path / "other")
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left


# ----------------------------------------------------------------------------- hostile and mismatched files


@pytest.fixture
def saved(grid, tmp_path) -> Path:  # type: ignore[no-untyped-def]
    env, prefs = grid
    NeuralRegretLearner(env.observation_space, env.action_space, n_members=2, **FAST).learn(prefs).save(
        tmp_path / "m"
    )
    return tmp_path / "m"


def _edit_config(folder: Path, edit) -> None:  # type: ignore[no-untyped-def]
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))


def _one_line_error(folder: Path, match: str, cls: type[NeuralLearner] = NeuralLearner) -> None:
    with pytest.raises(ValueError, match=match) as info:
        cls.load(folder)
    assert "\n" not in str(info.value) and str(folder) in str(info.value)


def test_wrong_version_or_class_is_refused(saved) -> None:  # type: ignore[no-untyped-def]
    _one_line_error(saved, "expected NeuralAdvantageLearner", NeuralAdvantageLearner)
    _edit_config(saved, lambda c: c.update(format_version=NEURAL_FORMAT_VERSION + 1))
    _one_line_error(saved, f"format_version {NEURAL_FORMAT_VERSION + 1}, expected {NEURAL_FORMAT_VERSION}")
    _edit_config(
        saved, lambda c: c.update(format_version=NEURAL_FORMAT_VERSION, **{"class": "RegretLearner"})
    )
    _one_line_error(saved, "holds a 'RegretLearner'")


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda c: c["params"].update(hidden_sizes=[32, 64]), "model.pt: .* is torch.float32 .*expected"),
        (
            lambda c: c["params"].update(n_members=3),
            r"model.pt: the state_dict does not fit .*missing \['members.2",
        ),
        (lambda c: c["params"].update(n_members=1), "model.pt: the state_dict does not fit"),
        (lambda c: c["params"].update(fourier_features=3), "model.pt: .*expected"),
        (lambda c: c["params"].update(nonsense=1), "the saved params do not fit NeuralRegretLearner"),
        (lambda c: c["params"].update(beta=-1.0), "the saved params do not fit .*beta"),
        (
            lambda c: c["observation_space"].update(shape=[3]),
            "observation_space: expected numeric bounds of shape",
        ),
        (
            lambda c: c["action_space"].update(type="MultiBinary"),
            "action_space: expected type Discrete or Box",
        ),
        (lambda c: c["action_space"].update(n=0), "action_space: expected integers n >= 1"),
        (lambda c: c["state"].update(epochs_done_="many"), "state.epochs_done_: expected a number"),
        (lambda c: c["state"].update(history_=[{"epoch": "x"}]), "state.history_"),
        (lambda c: c.pop("params"), "expected 'params' and 'state' objects"),
    ],
)
def test_mismatched_settings_are_one_line(saved, edit, match) -> None:  # type: ignore[no-untyped-def]
    _edit_config(saved, edit)
    _one_line_error(saved, match)


def test_a_pickle_in_the_model_file_is_refused_and_never_run(saved, tmp_path) -> None:  # type: ignore[no-untyped-def]
    marker = tmp_path / "ran"

    class Hostile:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (Path.touch, (marker,))

    state = torch.load(saved / "model.pt", weights_only=True)
    torch.save({**state, "extra": Hostile()}, saved / "model.pt")
    _one_line_error(saved, "model.pt: not a readable state_dict")
    (saved / "model.pt").write_bytes(pickle.dumps(Hostile()))
    _one_line_error(saved, "model.pt: not a readable state_dict")
    assert not marker.exists()


def test_a_pickled_array_or_a_missing_array_is_refused(saved) -> None:  # type: ignore[no-untyped-def]
    arrays = dict(np.load(saved / "arrays.npz"))
    buf = io.BytesIO()
    np.savez(buf, **{**arrays, "generator_state": np.array([object()], dtype=object)})
    (saved / "arrays.npz").write_bytes(buf.getvalue())
    _one_line_error(saved, "arrays.npz")
    np.savez(saved / "arrays.npz", **{k: v for k, v in arrays.items() if k != "generator_state"})
    _one_line_error(saved, "array 'generator_state' missing")
    np.savez(saved / "arrays.npz", **{**arrays, "generator_state": np.zeros(7, np.uint8)})
    _one_line_error(saved, "generator_state: not a torch generator state")


def test_wrong_shapes_dtypes_and_non_finite_weights_are_refused(saved) -> None:  # type: ignore[no-untyped-def]
    state = torch.load(saved / "model.pt", weights_only=True)
    name = next(iter(state))
    for bad, match in [
        (torch.zeros(3, 3), rf"{name} is torch.float32 \(3, 3\), expected"),
        (state[name].double(), f"{name} is torch.float64"),
        (torch.full_like(state[name], float("nan")), f"{name} holds non-finite numbers"),
    ]:
        torch.save({**state, name: bad}, saved / "model.pt")
        _one_line_error(saved, match)
    (saved / "model.pt").write_bytes(b"not a zip")
    _one_line_error(saved, "model.pt: not a readable state_dict")
    with zipfile.ZipFile(saved / "model.pt", "w") as z:
        z.writestr("x/data.pkl", b"garbage")
    _one_line_error(saved, "model.pt: not a readable state_dict")
    (saved / "model.pt").unlink()
    _one_line_error(saved, "model.pt: missing")


def test_a_missing_folder_is_one_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    _one_line_error(tmp_path / "nothing", "config.json: cannot read the saved config")


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Discrete(5, start=-2),
        gym.spaces.Box(-1.0, 2.0, (2, 3), np.float32),
        gym.spaces.Box(0, 255, (4,), np.uint8),
    ],
)
def test_spaces_round_trip(space: gym.Space) -> None:
    desc, arrays = space_config(space, "s")
    assert space_from_config(json.loads(json.dumps(desc)), arrays, "s", "here") == space


def test_bad_space_bounds_are_refused() -> None:
    desc, arrays = space_config(gym.spaces.Box(0.0, 1.0, (2,)), "s")
    with pytest.raises(ValueError, match="here: s: bounds with NaN or low > high"):
        space_from_config(desc, {"s_low": np.array([2.0, 0.0]), "s_high": arrays["s_high"]}, "s", "here")
    with pytest.raises(ValueError, match="s: only Discrete and Box"):
        space_config(gym.spaces.MultiBinary(3), "s")

"""The experiments' science on small hand-made MDPs (no delivery_env): cells, settings, summaries."""

from __future__ import annotations

import functools
import subprocess
import sys
import textwrap
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from rlhf.experiments.advantage_cells import (
    AdvantageLearnerSettings,
    AdvantageSettings,
    advantage_cells,
    learn_advantage_table,
    run_advantage_cell,
)
from rlhf.experiments.domain import build_mdp, evaluator_for, policy_set_for
from rlhf.experiments.human_partitions import HumanSettings, human_cells, partition_indices
from rlhf.experiments.runner import run_cells
from rlhf.experiments.seeds import dataset_seed
from rlhf.experiments.shaping import ShapingSettings, run_shaping_cell, shaping_cells
from rlhf.experiments.stats import NEAR_OPTIMAL_THRESHOLD
from rlhf.experiments.sweep import SweepSettings, run_sweep_cell, summarize_sweep, sweep_cells
from rlhf.labelers import make_synthetic_dataset
from rlhf.learners import AdvantageLearner, PartialReturnLearner


@dataclass(frozen=True)
class TinyDomain:
    """A domain of hand-made MDPs: spec ``{"seed": k, "name": ...}`` → ``build(k)``."""

    build: Callable[[int], Any]
    env_class: Any = None

    def mdp(self, spec: Mapping[str, Any]) -> Any:
        return self.build(int(spec["seed"]))

    def env(self, spec: Mapping[str, Any], max_episode_steps: int) -> gym.Env[Any, Any]:
        return self.env_class(build_mdp(self, spec), max_episode_steps=max_episode_steps)


def specs(n: int) -> list[dict[str, Any]]:
    return [{"seed": i, "name": f"tiny_{i}"} for i in range(n)]


@pytest.fixture(scope="module")
def domain(mdps: Any) -> TinyDomain:
    return TinyDomain(
        build=functools.partial(mdps.random_mdp, n_states=8, n_actions=3), env_class=mdps.TabularEnv
    )


def test_sweep_cell_records_the_learners_losses_and_is_deterministic(domain: TinyDomain) -> None:
    settings = SweepSettings(sizes=(40,), labels=("noiseless",), models=("partial_return",), gamma=0.9)
    (cell,) = sweep_cells(settings, specs(1))
    first, second = run_sweep_cell(cell, domain), run_sweep_cell(cell, domain)
    science = {k: v for k, v in first.items() if not k.endswith("_seconds")}
    assert science == {k: v for k, v in second.items() if not k.endswith("_seconds")}
    assert first["near_optimal"] == (first["scaled_return"] > NEAR_OPTIMAL_THRESHOLD)
    # The recorded final loss is Eq. 1 on the training set, as a fresh evaluation computes it.
    mdp = build_mdp(domain, cell["mdp"])
    rng = np.random.default_rng(dataset_seed(cell["mdp"], 40, "noiseless", 0))
    data = make_synthetic_dataset(mdp, 40, rng, label_model="regret", noise="noiseless", gamma=0.9)
    learner = PartialReturnLearner(mdp, init_params=np.asarray(first["weights"]), seed=0, device="cpu")
    assert first["final_loss"] == pytest.approx(learner.loss(data), rel=1e-9)
    assert first["best_loss"] <= first["final_loss"] + 1e-12


def test_summarize_sweep_pairs_models_by_mdp() -> None:
    cells = [
        {"labels": "noiseless", "size": 10, "model": m, "mdp": {"name": n}}
        for n in ("a", "b", "c")
        for m in ("partial_return", "regret")
    ]
    returns = {("a", "partial_return"): 0.5, ("a", "regret"): 1.0, ("b", "partial_return"): 0.95}
    results = [{"scaled_return": returns.get((c["mdp"]["name"], c["model"]), 0.95)} for c in cells]
    summary = summarize_sweep(cells, results)
    by_model = {g["model"]: g for g in summary["groups"]}
    assert by_model["partial_return"]["fraction_near_optimal"] == pytest.approx(2 / 3)
    assert by_model["regret"]["fraction_near_optimal"] == 1.0
    (test,) = summary["wilcoxon"]
    assert test["wilcoxon"]["n_x_better"] == 1 and test["wilcoxon"]["n_y_better"] == 0
    assert summary["checks"]["regret_at_least_partial_return_everywhere"] is True


def test_settings_are_validated_with_the_field_named() -> None:
    with pytest.raises(ValueError, match=r"^sizes: expected positive"):
        SweepSettings(sizes=(0,))
    with pytest.raises(ValueError, match=r"^labels: expected noiseless or stochastic"):
        SweepSettings(sizes=(1,), labels=("loud",))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"^gamma:"):
        HumanSettings(partitions=(1,), seeds=(0,), gamma=1.0)
    with pytest.raises(ValueError, match=r"^n_steps:"):
        AdvantageLearnerSettings.resolve(n_steps=0)
    with pytest.raises(ValueError, match=r"^total_timesteps / eval_freq:"):
        ShapingSettings(("true_reward",), 1, 10, 20, 5, AdvantageLearnerSettings.resolve())
    assert SweepSettings(sizes=(30, 10, 30)).sizes == (10, 30)


def test_advantage_learner_settings_come_from_the_public_training_defaults() -> None:
    defaults = AdvantageLearner.training_defaults()
    s = AdvantageLearnerSettings.resolve()
    assert (s.learning_rate, s.n_steps) == (defaults.learning_rate, defaults.n_steps)
    assert AdvantageLearnerSettings.resolve(7, 0.2).as_dict() == {
        "learning_rate": 0.2,
        "n_steps": 7,
        "init_std": 0.0,
        "optimizer": "adam",
        "select_best": True,
    }


def test_advantage_arms_share_the_dataset_seed_and_record_losses(domain: TinyDomain) -> None:
    settings = AdvantageSettings(
        sizes=(30,),
        labels=("noiseless",),
        learner=AdvantageLearnerSettings.resolve(50),
        gamma=0.9,
        device="cpu",
    )
    with_arm, without_arm = advantage_cells(settings, specs(1), (True, False))
    assert {k: v for k, v in with_arm.items() if k != "include_absorbing"} == {
        k: v for k, v in without_arm.items() if k != "include_absorbing"
    }
    result = run_advantage_cell(with_arm, domain)
    assert result["n_steps_done"] == 50
    assert result["best_loss"] <= result["final_loss"] + 1e-12
    table, _ = learn_advantage_table(with_arm, domain)
    assert result["max_advantage_mean"] == pytest.approx(table.max(axis=1)[:-2].mean(), abs=1e-6)
    _, info_without = learn_advantage_table(without_arm, domain)
    assert info_without["fraction_pairs_with_absorbing"] <= result["fraction_pairs_with_absorbing"]


def test_shaping_cell_on_a_tiny_env_counts_episodes(domain: TinyDomain) -> None:
    settings = ShapingSettings(
        rewards=("true_reward", "optimal_advantage"),
        n_seeds=1,
        total_timesteps=300,
        eval_freq=100,
        size=20,
        learner=AdvantageLearnerSettings.resolve(10),
        max_episode_steps=50,
        gamma=0.9,
        device="cpu",
    )
    cells = shaping_cells(settings, specs(1))
    results = [run_shaping_cell(c, domain) for c in cells]
    for res in results:
        assert res["timesteps"] == [0, 100, 200, 300]
        assert res["episodes"] >= 300 // 50 - 1  # episodes of at most 50 steps; the last may be cut
        assert 0.0 <= res["aac"] <= 2.0


def test_cells_run_through_the_runner_with_a_bound_domain(domain: TinyDomain, tmp_path: Path) -> None:
    settings = SweepSettings(
        sizes=(20,), labels=("noiseless",), models=("partial_return", "regret"), gamma=0.9
    )
    cells = sweep_cells(settings, specs(2))
    fn = functools.partial(run_sweep_cell, domain=domain)
    results = run_cells(cells, fn, tmp_path / "run", backend="serial", progress=False)
    assert len(results) == 4 and all("final_loss" in r for r in results)
    assert policy_set_for(domain, specs(1)[0], 0.9) is policy_set_for(domain, specs(1)[0], 0.9)
    assert evaluator_for(domain, specs(1)[0], 0.9) is evaluator_for(domain, specs(1)[0], 0.9)


def test_human_cells_cut_equal_partitions_of_the_smallest_condition() -> None:
    settings = HumanSettings(partitions=(2, 1), seeds=(0,), models=("regret",))
    cells = human_cells(settings, "/data", {"A": 10, "B": 7})
    assert {(c["condition"], c["partitions"], c["size"]) for c in cells} == {
        ("A", 1, 7),
        ("A", 2, 3),
        ("B", 1, 7),
        ("B", 2, 3),
    }
    parts = partition_indices(10, 2, 3, seed=1)
    assert len(set(np.concatenate(parts).tolist())) == 6


def test_experiments_import_without_delivery_env() -> None:
    code = textwrap.dedent(
        """
        import sys

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name == "delivery_env" or name.startswith("delivery_env."):
                    raise ImportError("blocked: " + name)
                return None

        sys.meta_path.insert(0, Block())
        import rlhf.experiments.absorbing, rlhf.experiments.advantage_vs_reward, rlhf.experiments.human_partitions
        import rlhf.experiments.shaping, rlhf.experiments.sweep
        print("ok")
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"

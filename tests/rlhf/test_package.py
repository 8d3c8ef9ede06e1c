"""The package as a whole: importable without the domain package, an eager public API with a
version, the MDP contract enforced through one adapter, no private torch calls."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

import rlhf
from rlhf.types import (
    ExpectedFeatures,
    MDPArrays,
    RewardWeights,
    SparseTransitions,
    TabularMDP,
    TransitionFeatures,
    as_tabular_mdp,
)

RLHF = Path(rlhf.__file__).resolve().parent


def test_rlhf_and_its_learners_import_and_run_without_delivery_env() -> None:
    """A meta-path finder refuses ``delivery_env``; ``import rlhf`` and a learner on plain arrays still work."""
    code = textwrap.dedent(
        """
        import sys

        class Block:
            def find_spec(self, name, path=None, target=None):
                if name == "delivery_env" or name.startswith("delivery_env."):
                    raise ImportError("blocked: " + name)
                return None

        sys.meta_path.insert(0, Block())
        import numpy as np
        import rlhf
        from rlhf.learners import AdvantageLearner, ExactRegretLearner, RegretLearner
        import rlhf.models, rlhf.sb3_agents, rlhf.experiments, rlhf.plotting, rlhf.rollouts, rlhf.teachers
        p = np.zeros((3, 2, 3)); p[0, 0, 1] = p[0, 1, 0] = p[1, 0, 2] = p[1, 1, 0] = 1.0; p[2, :, 2] = 1.0
        phi = np.zeros((3, 2, 3, 2)); phi[1, 0, 2, 1] = 1.0; phi[0, :, :, 0] = phi[1, 1, 0, 0] = 1.0
        phi *= (p > 0)[..., None]

        class MDP:
            transition_matrix = p
            feature_matrix = phi
            terminal_mask = np.array([False, False, True])
            initial_state_dist = np.array([0.5, 0.5, 0.0])
            reward_weights = np.array([-1.0, 5.0])

        data = rlhf.make_synthetic_dataset(MDP(), 50, np.random.default_rng(0))
        AdvantageLearner(MDP(), n_steps=5, device="cpu").learn(data)
        ExactRegretLearner(MDP(), n_steps=5, device="cpu").learn(data)
        assert "delivery_env" not in sys.modules
        print("ok", rlhf.__version__)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok ")


def test_public_api_is_eager_and_versioned() -> None:
    assert isinstance(rlhf.__version__, str) and rlhf.__version__
    assert not hasattr(rlhf, "__getattr__")  # no lazy attributes: every name is a real import
    for name in rlhf.__all__:
        assert getattr(rlhf, name) is not None, name


def test_no_private_torch_or_numpy_calls_and_no_mdp_probing() -> None:
    """Public APIs only: no ``torch._x`` / ``np._x`` names, no ``getattr(mdp, ...)`` probing of MDPs
    (the optional members are declared Protocols in ``rlhf.types``), no private names imported
    across modules."""
    for path in RLHF.rglob("*.py"):
        text = path.read_text()
        assert not re.search(r"\b(torch|np|numpy)\._[a-z]", text), path
        assert not re.search(r"getattr\(\s*mdp", text), path
        assert not re.search(r"from rlhf\.[\w.]+ import [^\n]*\b_[a-z]", text), path


def test_no_module_of_rlhf_is_over_600_lines() -> None:
    lines = {str(p.relative_to(RLHF)): len(p.read_text().splitlines()) for p in RLHF.rglob("*.py")}
    long = {name: n for name, n in lines.items() if n > 600}
    assert not long, long


def test_as_tabular_mdp_reads_the_declared_members(mdps) -> None:
    mdp = mdps.random_mdp(0)
    assert (
        isinstance(mdp, TabularMDP) and isinstance(mdp, ExpectedFeatures) and isinstance(mdp, RewardWeights)
    )
    assert not isinstance(mdp, SparseTransitions) and not isinstance(mdp, TransitionFeatures)
    a = as_tabular_mdp(mdp)
    assert isinstance(a, MDPArrays) and as_tabular_mdp(a) is a
    assert (a.n_states, a.n_actions, a.n_features) == (7, 3, 4)
    np.testing.assert_allclose(
        a.expected_features[~mdp.terminal_mask], mdp.expected_features[~mdp.terminal_mask]
    )
    assert np.all(a.expected_features[mdp.terminal_mask] == 0)
    with pytest.raises(ValueError, match="read-only"):
        a.terminal_mask[0] = True
    # Realised features from the dense tensor, zero from absorbing states.
    s, act, s2 = np.array([0, 5]), np.array([1, 2]), np.array([3, 5])
    phi = a.transition_features(s, act, s2)
    np.testing.assert_array_equal(phi[0], mdp.feature_matrix[0, 1, 3])
    np.testing.assert_array_equal(phi[1], 0.0)

    class Sparse:
        """Only the sparse matrix and the expected features: the dense ones are never read."""

        transition_sparse = sp.csr_matrix(mdp.transition_matrix.reshape(-1, 7))
        expected_features = mdp.expected_features
        terminal_mask = mdp.terminal_mask
        initial_state_dist = mdp.initial_state_dist

        @property
        def transition_matrix(self):
            raise AssertionError("dense transitions read")

        @property
        def feature_matrix(self):
            raise AssertionError("dense features read")

    sparse = as_tabular_mdp(Sparse())  # type: ignore[arg-type]
    assert sparse.is_sparse and sparse.reward_weights is None
    np.testing.assert_allclose(sparse.transition_matrix, mdp.transition_matrix)
    with pytest.raises(ValueError, match="no reward_weights"):
        _ = sparse.reward_matrix


def test_as_tabular_mdp_refuses_bad_mdps(mdps) -> None:
    mdp = mdps.random_mdp(0)
    with pytest.raises(TypeError, match="expected a TabularMDP"):
        as_tabular_mdp(object())  # type: ignore[arg-type]
    bad = mdps.TinyMDP(
        mdp.transition_matrix * 2,
        mdp.feature_matrix,
        mdp.terminal_mask,
        mdp.initial_state_dist,
        mdp.reward_weights,
    )
    with pytest.raises(ValueError, match="sum to 2"):
        as_tabular_mdp(bad)
    short = mdps.TinyMDP(
        mdp.transition_matrix,
        mdp.feature_matrix,
        mdp.terminal_mask[:3],
        mdp.initial_state_dist,
        mdp.reward_weights,
    )
    with pytest.raises(ValueError, match=r"terminal_mask: expected shape \(7,\)"):
        as_tabular_mdp(short)
    nan_w = mdps.TinyMDP(
        mdp.transition_matrix,
        mdp.feature_matrix,
        mdp.terminal_mask,
        mdp.initial_state_dist,
        np.full(4, np.nan),
    )
    with pytest.raises(ValueError, match="reward_weights"):
        as_tabular_mdp(nan_w)


def test_the_rlhf_tests_do_not_use_the_domain() -> None:
    """``rlhf``'s tests run on the hand-made MDPs and envs of ``tests/rlhf/conftest.py``; what only the
    delivery domain pins down is tested in ``tests/delivery_env``."""
    domain = re.compile(r"^\s*(import delivery_env|from delivery_env)|delivery_env[/]", re.MULTILINE)
    for path in sorted(Path(__file__).parent.glob("*.py")):
        assert not domain.search(path.read_text()), path.name

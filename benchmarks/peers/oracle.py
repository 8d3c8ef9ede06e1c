"""A venv-neutral Q-network oracle: ``A*(s, a) ≈ Q(s, a) − max_a' Q(s, a')`` from plain arrays.

The peer benchmark runs in two venvs (the project's, and imitation's with gymnasium 0.29 / SB3 2.2.1),
so an SB3 ``model.zip`` (pickles, version-bound) cannot be shared between them. An oracle folder holds
instead

* ``q_net.npz``: the MLP's weights ``w0, b0, w1, b1, ...`` (``w_i`` is ``(in, out)``, float32), and
* ``oracle.json``: ``{"format": "peers.q_mlp", "format_version": 1, "env_id", "obs_dim", "n_actions",
  "hidden": [...], "activation": "relu", "mean_return", "std_return", "n_eval_episodes", "source"}``.

``Q(o) = W_k relu(... relu(W_0 o + b_0) ...) + b_k`` over the flat float32 observation, which is
what SB3's DQN ``MlpPolicy`` computes (its features extractor only flattens). This module needs only
numpy and the standard library; it reads and writes files through the project's ``rlhf.io``
(in imitation's venv without importing the rest of ``rlhf``, see :func:`project_io`).
"""

from __future__ import annotations

import importlib.util
import os
import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

FORMAT = "peers.q_mlp"
FORMAT_VERSION = 1
ACTIVATIONS = ("relu", "tanh")


def project_io() -> Any:
    """The project's ``rlhf.io`` module, in either venv.

    In the project's venv ``rlhf`` is installed: plain ``import rlhf.io``. In imitation's venv it is
    not, and importing the whole package (written for gymnasium 1.x and SB3 ≥ 2.3) is not wanted, so
    ``rlhf`` is registered as a bare package over the repository's ``rlhf/`` folder (its
    ``__init__`` not run) and only ``rlhf.io`` and what it imports (``rlhf.safe_json``: numpy and
    the standard library) are loaded from it.
    """
    if "rlhf" not in sys.modules and importlib.util.find_spec("rlhf") is None:
        package = types.ModuleType("rlhf")
        package.__path__ = [str(Path(__file__).resolve().parents[2] / "rlhf")]
        sys.modules["rlhf"] = package
    return importlib.import_module("rlhf.io")


@dataclass(frozen=True)
class QOracle:
    """A Q-network as plain arrays; ``weights[i]`` is ``(in, out)``, ``biases[i]`` is ``(out,)``."""

    weights: tuple[NDArray[np.float32], ...]
    biases: tuple[NDArray[np.float32], ...]
    activation: str
    info: dict[str, Any]

    def __post_init__(self) -> None:
        if not self.weights or len(self.weights) != len(self.biases):
            raise ValueError(
                f"QOracle: {len(self.weights)} weight matrices and {len(self.biases)} bias vectors; "
                "expected the same number, at least 1"
            )
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"QOracle: activation {self.activation!r}; expected one of {ACTIVATIONS}")
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if w.ndim != 2 or b.shape != (w.shape[1],):
                raise ValueError(f"QOracle: layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[0] != self.weights[i - 1].shape[1]:
                raise ValueError(
                    f"QOracle: layer {i} takes {w.shape[0]} inputs, layer {i - 1} gives "
                    f"{self.weights[i - 1].shape[1]}"
                )
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise ValueError(f"QOracle: layer {i} has non-finite weights")

    @property
    def obs_dim(self) -> int:
        return int(self.weights[0].shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.weights[-1].shape[1])

    def q_values(self, observations: NDArray[Any]) -> NDArray[np.float64]:
        """``(n, A)``: ``Q(o, ·)`` for observations ``(n, obs_dim)`` (or ``(n, *shape)``, flattened)."""
        x = np.asarray(observations, dtype=np.float32).reshape(len(observations), -1)
        if x.shape[1] != self.obs_dim:
            raise ValueError(
                f"QOracle: observations have {x.shape[1]} features, the network takes {self.obs_dim}"
            )
        act = np.tanh if self.activation == "tanh" else (lambda h: np.maximum(h, 0.0))
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = x @ w + b
            if i < len(self.weights) - 1:
                x = act(x)
        return x.astype(np.float64)

    def advantages(self, observations: NDArray[Any]) -> NDArray[np.float64]:
        """``(n, A)``: ``Q(o, a) − max_a' Q(o, a')`` (≤ 0, max exactly 0)."""
        q = self.q_values(observations)
        return q - q.max(axis=1, keepdims=True)

    def transition_advantages(self, segments: Any) -> NDArray[np.float64]:
        """``(N, L)``: ``A*(o_t, a_t)`` of :class:`rlhf.rollouts.RolloutSegments`, 0 where absorbing.

        This makes a ``QOracle`` an :class:`rlhf.teachers.AdvantageOracle`, so the project's
        ``RegretTeacher`` and the benchmark's imitation-side ``RegretGatherer`` label from the same A*.
        """
        actions = np.asarray(segments.actions, dtype=np.int64)
        n, length = actions.shape
        obs = np.asarray(segments.observations)[:, :-1].reshape(n * length, -1)
        adv = self.advantages(obs)[np.arange(n * length), actions.reshape(-1)].reshape(n, length)
        return np.where(np.asarray(segments.absorbing, dtype=bool), 0.0, adv)

    def greedy(self, observations: NDArray[Any]) -> NDArray[np.int64]:
        """``(n,)``: ``argmax_a Q(o, a)`` (the oracle's policy)."""
        return np.argmax(self.q_values(observations), axis=1).astype(np.int64)


def save_oracle(
    out_dir: str | os.PathLike[str],
    weights: list[NDArray[Any]],
    biases: list[NDArray[Any]],
    info: dict[str, Any],
    activation: str = "relu",
) -> Path:
    """Write ``q_net.npz`` then ``oracle.json`` (last, so a killed write leaves no complete-looking folder)."""
    io = project_io()
    oracle = QOracle(
        tuple(np.asarray(w, dtype=np.float32) for w in weights),
        tuple(np.asarray(b, dtype=np.float32) for b in biases),
        activation,
        dict(info),
    )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, NDArray[Any]] = {}
    for i, (w, b) in enumerate(zip(oracle.weights, oracle.biases)):
        arrays[f"w{i}"], arrays[f"b{i}"] = w, b
    io.write_npz(out / "q_net.npz", **arrays)
    desc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "obs_dim": oracle.obs_dim,
        "n_actions": oracle.n_actions,
        "hidden": [int(w.shape[1]) for w in oracle.weights[:-1]],
        "activation": activation,
        **{k: v for k, v in info.items() if k not in ("format", "format_version")},
    }
    io.write_json(out / "oracle.json", desc)
    return out


def load_oracle(oracle_dir: str | os.PathLike[str]) -> QOracle:
    """Read an oracle folder written by :func:`save_oracle`; one ``ValueError`` per problem."""
    io = project_io()
    folder = Path(oracle_dir)
    desc = io.read_json(folder / "oracle.json")
    where = str(folder / "oracle.json")
    if not isinstance(desc, dict) or desc.get("format") != FORMAT:
        raise ValueError(f"{where}: not a peers Q-network oracle (expected format {FORMAT!r})")
    if desc.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{where}: format_version {desc.get('format_version')!r}; this reader reads {FORMAT_VERSION}"
        )
    hidden = desc.get("hidden")
    if not isinstance(hidden, list) or not all(isinstance(h, int) and h > 0 for h in hidden):
        raise ValueError(f"{where}: 'hidden' must be a list of positive integers, got {hidden!r}")
    arrays = io.read_npz(folder / "q_net.npz", kinds=frozenset("f"))
    n_layers = len(hidden) + 1
    expected = {f"{p}{i}" for i in range(n_layers) for p in "wb"}
    if set(arrays) != expected:
        raise ValueError(
            f"{folder / 'q_net.npz'}: arrays {sorted(arrays)}; expected {sorted(expected)} for hidden {hidden}"
        )
    oracle = QOracle(
        tuple(arrays[f"w{i}"].astype(np.float32) for i in range(n_layers)),
        tuple(arrays[f"b{i}"].astype(np.float32) for i in range(n_layers)),
        str(desc.get("activation")),
        desc,
    )
    widths = [int(w.shape[1]) for w in oracle.weights[:-1]]
    if widths != hidden:
        raise ValueError(f"{where}: declares hidden {hidden}; the weights have hidden layers {widths}")
    if (oracle.obs_dim, oracle.n_actions) != (desc.get("obs_dim"), desc.get("n_actions")):
        raise ValueError(
            f"{where}: declares obs_dim {desc.get('obs_dim')!r}, n_actions {desc.get('n_actions')!r}; the "
            f"weights have {oracle.obs_dim} and {oracle.n_actions}"
        )
    return oracle

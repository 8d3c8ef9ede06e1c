"""The segment store: :class:`RolloutSegments` and :class:`RolloutPreferences`, validated, on disk as ``.npz``."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlhf.arrays import readonly
from rlhf.datasets import PreferenceDataset, check_labels
from rlhf.io import ReadLimits, loads_json, read_npz, write_npz
from rlhf.rollouts.base import (
    MAX_NPZ_BYTES,
    MAX_NPZ_MEMBERS,
    SEGMENTS_FORMAT_VERSION,
    STATE_KEY,
    check_count,
    json_object,
)
from rlhf.segments import Segments

__all__ = ["RolloutPreferences", "RolloutSegments"]


_WHERE = "RolloutSegments"


def _is_numeric(a: NDArray[Any]) -> bool:
    return bool(np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_)


def _check_observations_and_actions(obs: NDArray[Any], act: NDArray[Any], n_actions: Any) -> int:
    """The shapes ``(N, L + 1, ...)`` and ``(N, L)``, numeric observations, actions in range; returns A."""
    if act.ndim != 2 or act.shape[1] < 1:
        raise ValueError(f"{_WHERE}: actions must be (N, L) with L >= 1, got {act.shape}")
    n, length = act.shape
    if obs.ndim < 2 or obs.shape[:2] != (n, length + 1):
        raise ValueError(f"{_WHERE}: observations must be ({n}, {length + 1}, ...), got {obs.shape}")
    if obs.dtype == object or not _is_numeric(obs):
        raise ValueError(f"{_WHERE}: observations must be numeric, got dtype {obs.dtype}")
    count = check_count(f"{_WHERE}: n_actions", n_actions)
    if act.size and (not np.issubdtype(act.dtype, np.integer) or act.min() < 0 or act.max() >= count):
        raise ValueError(f"{_WHERE}: actions must be integers in 0..{count - 1}")
    return count


def _check_step_array(name: str, values: Any, shape: tuple[int, ...], boolean: bool) -> NDArray[Any]:
    a = np.asarray(values)
    if a.shape != shape:
        raise ValueError(f"{_WHERE}: {name} must be {shape}, got {a.shape}")
    if boolean and a.dtype != np.bool_:
        raise ValueError(f"{_WHERE}: {name} must be boolean, got dtype {a.dtype}")
    return a.astype(np.bool_ if boolean else np.float64)


def _check_step_arrays(
    rewards: Any, terminated: Any, absorbing: Any, shape: tuple[int, ...]
) -> tuple[NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """``rewards`` (finite floats), ``terminated`` and ``absorbing`` (booleans), each ``(N, L)``."""
    r = _check_step_array("rewards", rewards, shape, boolean=False)
    term = _check_step_array("terminated", terminated, shape, boolean=True)
    absorb = _check_step_array("absorbing", absorbing, shape, boolean=True)
    if not np.all(np.isfinite(r)):
        raise ValueError(f"{_WHERE}: rewards contain NaN or infinite values")
    return r, term, absorb


def _check_absorbing(
    obs: NDArray[Any], rewards: NDArray[np.float64], term: NDArray[np.bool_], absorbing: NDArray[np.bool_]
) -> None:
    """After a termination every transition is absorbing: zero reward, the observation kept."""
    n, length = absorbing.shape
    ended = np.zeros((n, length), dtype=bool)
    ended[:, 1:] = (term | absorbing)[:, :-1]
    if np.any(ended & ~absorbing):
        i, t = np.argwhere(ended & ~absorbing)[0]
        raise ValueError(
            f"{_WHERE}: segment {i} transition {t} follows a termination but is not marked absorbing"
        )
    if np.any(term & absorbing):
        raise ValueError(f"{_WHERE}: a transition cannot both terminate and be absorbing")
    if np.any(rewards[absorbing] != 0):
        raise ValueError(f"{_WHERE}: absorbing transitions must have zero reward")
    if length and n and not np.array_equal(obs[:, 1:][absorbing], obs[:, :-1][absorbing]):
        raise ValueError(f"{_WHERE}: absorbing transitions must keep the observation unchanged")


def _check_states(states: Any, absorbing: NDArray[np.bool_]) -> NDArray[np.int64]:
    """``(N, L + 1)`` non-negative integers that stay put on absorbing transitions."""
    n, length = absorbing.shape
    st = np.asarray(states)
    if st.shape != (n, length + 1) or (st.size and not np.issubdtype(st.dtype, np.integer)):
        raise ValueError(f"{_WHERE}: states must be ({n}, {length + 1}) integers, got {st.dtype} {st.shape}")
    if st.size and st.min() < 0:
        raise ValueError(f"{_WHERE}: states must be non-negative, found {st.min()}")
    if np.any(st[:, 1:][absorbing] != st[:, :-1][absorbing]):
        raise ValueError(f"{_WHERE}: absorbing transitions must stay in their (terminal) state")
    return st.astype(np.int64)


def _check_info(key: Any, values: Any, absorbing: NDArray[np.bool_]) -> NDArray[np.float64]:
    """One info array: an identifier name, numeric finite ``(N, L, ...)``, zero where absorbing."""
    n, length = absorbing.shape
    if not isinstance(key, str) or not key.isidentifier():
        raise ValueError(f"{_WHERE}: info names must be identifiers, got {key!r}")
    a = np.asarray(values)
    if a.shape[:2] != (n, length) or not _is_numeric(a):
        raise ValueError(
            f"{_WHERE}: info {key!r} must be numeric ({n}, {length}, ...), got {a.dtype} {a.shape}"
        )
    out = a.astype(np.float64)
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{_WHERE}: info {key!r} contains NaN or infinite values")
    if np.any(out[absorbing] != 0):
        raise ValueError(f"{_WHERE}: info {key!r} must be zero on absorbing transitions")
    return out


@dataclass(frozen=True, eq=False)
class RolloutSegments:
    """``N`` segments of ``L`` transitions cut from rollouts; arrays are read-only.

    Invariants (checked): once a transition has ``terminated`` (or is ``absorbing``), every later one
    is ``absorbing``; absorbing transitions have zero reward and info arrays, and keep the observation
    (and state) where it is. The first transition may already be absorbing (a segment that starts
    after termination).
    """

    observations: NDArray[Any]
    """``(N, L + 1, *obs_shape)``: o_0 … o_L (int64 indices for ``Discrete`` observations)."""
    actions: NDArray[np.int64]
    """``(N, L)``: a_0 … a_{L−1} in ``0 .. n_actions − 1``."""
    rewards: NDArray[np.float64]
    """``(N, L)``: the env's (true) reward of each transition; 0 where absorbing."""
    terminated: NDArray[np.bool_]
    """``(N, L)``: the transition entered a terminal state."""
    absorbing: NDArray[np.bool_]
    """``(N, L)``: the transition is from the absorbing state (after termination): the mask."""
    n_actions: int
    """Size of the ``Discrete`` action space."""
    states: NDArray[np.int64] | None = None
    """``(N, L + 1)``: tabular states (``info["state"]``), where the env reports them."""
    infos: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    """Declared per-transition info arrays, each ``(N, L, ...)`` (e.g. ``"features"`` ``(N, L, K)``)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)
    """JSON-able description (env id, policy, pairing, ...)."""

    def __post_init__(self) -> None:
        obs, act = np.asarray(self.observations), np.asarray(self.actions)
        n_actions = _check_observations_and_actions(obs, act, self.n_actions)
        rewards, term, absorbing = _check_step_arrays(
            self.rewards, self.terminated, self.absorbing, act.shape
        )
        _check_absorbing(obs, rewards, term, absorbing)
        object.__setattr__(self, "n_actions", n_actions)
        object.__setattr__(self, "observations", readonly(obs))
        object.__setattr__(self, "actions", readonly(act.astype(np.int64)))
        object.__setattr__(self, "rewards", readonly(rewards))
        object.__setattr__(self, "terminated", readonly(term))
        object.__setattr__(self, "absorbing", readonly(absorbing))
        if self.states is not None:
            object.__setattr__(self, "states", readonly(_check_states(self.states, absorbing)))
        infos = {k: readonly(_check_info(k, v, absorbing)) for k, v in dict(self.infos).items()}
        object.__setattr__(self, "infos", infos)
        object.__setattr__(self, "metadata", json_object(self.metadata, _WHERE))

    # ----------------------------------------------------------------- basics
    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def length(self) -> int:
        """L, transitions per segment."""
        return int(self.actions.shape[1])

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return tuple(int(d) for d in self.observations.shape[2:])

    @property
    def next_observations(self) -> NDArray[Any]:
        """``(N, L, *obs_shape)``: o_1 … o_L."""
        return self.observations[:, 1:]

    def has_absorbing(self) -> NDArray[np.bool_]:
        """``(N,)``: the segment has at least one absorbing-state transition (thesis §7.3)."""
        return np.asarray(self.absorbing.any(axis=1))

    def returns(self) -> NDArray[np.float64]:
        """``(N,)``: the partial return Σ_t r_t of each segment under the env's reward (Eq. 2)."""
        return np.asarray(self.rewards.sum(axis=1))

    def __repr__(self) -> str:
        return (
            f"RolloutSegments(n={len(self)}, L={self.length}, obs_shape={self.observation_shape}, "
            f"n_actions={self.n_actions}, states={self.states is not None}, infos={sorted(self.infos)})"
        )

    def __getitem__(
        self, index: slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]
    ) -> RolloutSegments:
        idx: Any = index if isinstance(index, slice) else np.asarray(index)
        if not isinstance(idx, slice) and idx.size == 0:
            idx = idx.astype(np.int64)
        return RolloutSegments(
            self.observations[idx],
            self.actions[idx],
            self.rewards[idx],
            self.terminated[idx],
            self.absorbing[idx],
            self.n_actions,
            None if self.states is None else self.states[idx],
            {k: v[idx] for k, v in self.infos.items()},
            self.metadata,
        )

    @staticmethod
    def concatenate(
        parts: Sequence[RolloutSegments], metadata: Mapping[str, Any] | None = None
    ) -> RolloutSegments:
        """Join segment batches of one env (same L, observation shape, actions, infos and states)."""
        parts = list(parts)
        if not parts:
            raise ValueError("concatenate: need at least one batch")
        p0 = parts[0]
        for p in parts[1:]:
            if (p.length, p.observation_shape, p.n_actions, sorted(p.infos), p.states is None) != (
                p0.length,
                p0.observation_shape,
                p0.n_actions,
                sorted(p0.infos),
                p0.states is None,
            ):
                raise ValueError("concatenate: batches differ in L, observations, actions, infos or states")
        return RolloutSegments(
            np.concatenate([p.observations for p in parts]),
            np.concatenate([p.actions for p in parts]),
            np.concatenate([p.rewards for p in parts]),
            np.concatenate([p.terminated for p in parts]),
            np.concatenate([p.absorbing for p in parts]),
            p0.n_actions,
            None if p0.states is None else np.concatenate([p.states for p in parts]),
            {k: np.concatenate([p.infos[k] for p in parts]) for k in p0.infos},
            p0.metadata if metadata is None else metadata,
        )

    # ----------------------------------------------------------------- tabular
    def to_segments(self) -> Segments:
        """The tabular :class:`rlhf.segments.Segments` (states and actions) for the tabular learners.

        Absorbing transitions map to the tabular absorbing semantics exactly: they start in the
        terminal state, which the MDP arrays give a zero-feature self-loop.

        Raises:
            ValueError: if the env reported no tabular state (``info["state"]``).
        """
        if self.states is None:
            raise ValueError(
                f"to_segments: these segments have no tabular states (the env's info has no {STATE_KEY!r})"
            )
        return Segments(self.states, self.actions)

    # ----------------------------------------------------------------- disk
    def _arrays(self, prefix: str = "") -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {
            f"{prefix}observations": self.observations,
            f"{prefix}actions": self.actions,
            f"{prefix}rewards": self.rewards,
            f"{prefix}terminated": self.terminated,
            f"{prefix}absorbing": self.absorbing,
            f"{prefix}n_actions": np.array(self.n_actions, dtype=np.int64),
            f"{prefix}metadata": np.array([json.dumps(dict(self.metadata), sort_keys=True)]),
        }
        if self.states is not None:
            out[f"{prefix}states"] = self.states
        for k, v in self.infos.items():
            out[f"{prefix}info_{k}"] = v
        return out

    @classmethod
    def _from_arrays(
        cls, arrays: Mapping[str, NDArray[Any]], path: Path, prefix: str = ""
    ) -> RolloutSegments:
        required = ("observations", "actions", "rewards", "terminated", "absorbing", "n_actions", "metadata")
        missing = [prefix + k for k in required if prefix + k not in arrays]
        if missing:
            raise ValueError(f"{path}: not rollout segments, missing keys {missing}")
        n_actions = arrays[prefix + "n_actions"]
        if n_actions.shape != () or not np.issubdtype(n_actions.dtype, np.integer):
            raise ValueError(f"{path}: {prefix}n_actions must be an integer scalar")
        metadata = _metadata_from(arrays[prefix + "metadata"], path)
        infos = {k[len(prefix) + 5 :]: v for k, v in arrays.items() if k.startswith(prefix + "info_")}
        try:
            return cls(
                arrays[prefix + "observations"],
                arrays[prefix + "actions"],
                arrays[prefix + "rewards"],
                arrays[prefix + "terminated"],
                arrays[prefix + "absorbing"],
                int(n_actions),
                arrays.get(prefix + "states"),
                infos,
                metadata,
            )
        except (ValueError, TypeError) as e:
            raise ValueError(f"{path}: {e}") from None

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (``.npz``, atomically, no pickles)."""
        write_npz(
            path,
            format_version=np.array(SEGMENTS_FORMAT_VERSION, dtype=np.int64),
            kind=np.array(["segments"]),
            **self._arrays(),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int = MAX_NPZ_BYTES) -> RolloutSegments:
        """Read segments written by :meth:`save` (``allow_pickle=False``, every array validated).

        Raises:
            ValueError: naming the file and the problem (not an ``.npz``, corrupt, pickled objects, an
                array header that does not match its data, more than ``max_bytes`` uncompressed, missing
                keys, unknown ``format_version``, broken invariants).
            FileNotFoundError: if ``path`` does not exist.
        """
        path = Path(path)
        arrays = _load_versioned(path, "segments", max_bytes)
        return cls._from_arrays(arrays, path)


def _metadata_from(arr: NDArray[Any], path: Path) -> dict[str, Any]:
    if arr.shape != (1,) or arr.dtype.kind != "U":
        raise ValueError(f"{path}: metadata must be one JSON string, got {arr.dtype} {arr.shape}")
    meta = loads_json(str(arr[0]), f"{path}: metadata")
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: metadata must be a JSON object, got {type(meta).__name__}")
    return meta


def _read_npz(path: Path, max_bytes: int) -> dict[str, NDArray[Any]]:
    """Every array of a rollout ``.npz``, read as a hostile file (:func:`rlhf.io.read_npz`) with
    ``max_bytes`` bounding the arrays together (and so each of them)."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    limits = ReadLimits(max_array_bytes=max_bytes, max_total_bytes=max_bytes, max_members=MAX_NPZ_MEMBERS)
    return read_npz(path, limits=limits)


def _load_versioned(path: Path, kind: str, max_bytes: int) -> dict[str, NDArray[Any]]:
    arrays = _read_npz(path, max_bytes)
    for key in ("format_version", "kind"):
        if key not in arrays:
            raise ValueError(f"{path}: not a rollout file of this package, missing key {key!r}")
    version, stored = arrays["format_version"], arrays["kind"]
    if version.shape != () or not np.issubdtype(version.dtype, np.integer):
        raise ValueError(
            f"{path}: format_version must be an integer scalar, got {version.dtype} {version.shape}"
        )
    if int(version) != SEGMENTS_FORMAT_VERSION:
        raise ValueError(
            f"{path}: unsupported format_version {int(version)} (this version reads {SEGMENTS_FORMAT_VERSION})"
        )
    if stored.shape != (1,) or stored.dtype.kind != "U" or str(stored[0]) != kind:
        raise ValueError(f"{path}: holds {stored!r}, expected {kind!r}")
    return arrays


@dataclass(frozen=True, eq=False)
class RolloutPreferences:
    """``N`` labelled pairs of rollout segments: ``labels = P(first ≻ second)`` in ``[0, 1]``.

    The rollout counterpart of :class:`rlhf.datasets.PreferenceDataset` (same label convention: 1 =
    first preferred, 0 = second, 0.5 = "same"); :meth:`to_preference_dataset` gives that one where the
    env has tabular states. Skipped pairs (a teacher's NaN labels) are not stored: use
    :func:`rlhf.teachers.label_pairs`, which drops them and counts them in the metadata.
    """

    first: RolloutSegments
    second: RolloutSegments
    labels: NDArray[np.float64]
    """``(N,)``: P(first ≻ second)."""
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = "RolloutPreferences"
        if not isinstance(self.first, RolloutSegments) or not isinstance(self.second, RolloutSegments):
            raise ValueError(f"{where}: first and second must be RolloutSegments")
        a, b = self.first, self.second
        if len(a) != len(b):
            raise ValueError(f"{where}: first has {len(a)} segments but second has {len(b)}")
        if (a.length, a.observation_shape, a.n_actions) != (b.length, b.observation_shape, b.n_actions):
            raise ValueError(f"{where}: first and second differ in L, observation shape or actions")
        labels = check_labels(self.labels, f"{where} labels")
        if labels.shape != (len(a),):
            raise ValueError(f"{where}: expected {len(a)} labels (one per pair), got {labels.shape[0]}")
        object.__setattr__(self, "labels", readonly(labels))
        object.__setattr__(self, "metadata", json_object(self.metadata, where))

    def __len__(self) -> int:
        return len(self.first)

    @property
    def length(self) -> int:
        return self.first.length

    def __repr__(self) -> str:
        return f"RolloutPreferences(n={len(self)}, L={self.length}, metadata={dict(self.metadata)!r})"

    def subset(
        self, index: slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]
    ) -> RolloutPreferences:
        idx: Any = index if isinstance(index, slice) else np.asarray(index)
        return RolloutPreferences(self.first[idx], self.second[idx], self.labels[idx], self.metadata)

    def to_preference_dataset(self) -> PreferenceDataset:
        """The tabular :class:`rlhf.datasets.PreferenceDataset` (needs tabular states)."""
        return PreferenceDataset(
            self.first.to_segments(), self.second.to_segments(), self.labels, dict(self.metadata)
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (``.npz``, atomically, no pickles)."""
        write_npz(
            path,
            format_version=np.array(SEGMENTS_FORMAT_VERSION, dtype=np.int64),
            kind=np.array(["preferences"]),
            labels=self.labels,
            metadata=np.array([json.dumps(dict(self.metadata), sort_keys=True)]),
            **self.first._arrays("first_"),
            **self.second._arrays("second_"),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str], max_bytes: int = MAX_NPZ_BYTES) -> RolloutPreferences:
        """Read preferences written by :meth:`save`; errors as :meth:`RolloutSegments.load`."""
        path = Path(path)
        arrays = _load_versioned(path, "preferences", max_bytes)
        for key in ("labels", "metadata"):
            if key not in arrays:
                raise ValueError(f"{path}: not rollout preferences, missing key {key!r}")
        first = RolloutSegments._from_arrays(arrays, path, "first_")
        second = RolloutSegments._from_arrays(arrays, path, "second_")
        try:
            return cls(first, second, arrays["labels"], _metadata_from(arrays["metadata"], path))
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

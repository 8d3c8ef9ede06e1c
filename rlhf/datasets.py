"""Preference datasets: pairs of segments with labels ``P(first ≻ second)`` (thesis §2, SPEC §1).

A :class:`PreferenceDataset` holds ``N`` pairs ``(σ1, σ2)`` as two :class:`~rlhf.segments.Segments`
batches and a label ``μ1 = P(σ1 ≻ σ2)`` per pair: 1 = first preferred, 0 = second preferred,
0.5 = "same", or any soft value in ``[0, 1]``. On disk it is one ``.npz`` file (no pickles) with a
``format_version``; :meth:`PreferenceDataset.load` refuses anything else with a message that names the
file and the problem.

Layout of the ``.npz`` file (format version 1)::

    format_version   int64 ()          1
    first_states     int64 (N, L+1)    states of the first segments
    first_actions    int64 (N, L)
    second_states    int64 (N, L+1)
    second_actions   int64 (N, L)
    labels           float64 (N,)      P(first ≻ second)
    metadata         str (1,)          a JSON object (e.g. {"condition": "Regret-Privileged"})
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlhf.arrays import readonly
from rlhf.io import DEFAULT_LIMITS, ReadLimits, check_int_range, loads_json, read_npz, write_npz
from rlhf.segments import Segments

FORMAT_VERSION = 1
"""Version of the ``.npz`` layout written by :meth:`PreferenceDataset.save`."""

_ARRAY_KEYS = ("first_states", "first_actions", "second_states", "second_actions", "labels")
_REQUIRED_KEYS = ("format_version", *_ARRAY_KEYS, "metadata")
_INT64_MAX = int(np.iinfo(np.int64).max)


def _json_copy(metadata: Mapping[str, Any], where: str) -> dict[str, Any]:
    if not isinstance(metadata, Mapping):
        raise ValueError(
            f"{where}: metadata must be a mapping (a JSON object), got {type(metadata).__name__}"
        )
    try:
        out: dict[str, Any] = json.loads(json.dumps(dict(metadata), allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: metadata must be JSON-serialisable ({e})") from None
    return out


def check_labels(labels: ArrayLike, where: str = "labels") -> NDArray[np.float64]:
    """Validate preference labels: a 1-D array of finite numbers in ``[0, 1]``; return them as float64.

    Raises:
        ValueError: naming ``where``, the first offending row and its value.
    """
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise ValueError(f"{where}: expected a 1-D array of labels (N,), got shape {arr.shape}")
    if arr.size and not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"{where}: expected numeric labels, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(arr) | (arr < 0) | (arr > 1))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"{where}: labels must be finite probabilities in [0, 1]; row {i} is {float(arr[i])!r} "
            f"({bad.size} bad row{'s' if bad.size > 1 else ''} in all)"
        )
    return arr


@dataclass(frozen=True, eq=False)
class PreferenceDataset:
    """``N`` labelled segment pairs; arrays are read-only.

    Args:
        first: ``N`` segments σ1 (states ``(N, L+1)``, actions ``(N, L)``).
        second: ``N`` segments σ2 of the same length ``L``.
        labels: ``(N,)`` float, ``P(σ1 ≻ σ2)`` in ``[0, 1]`` (1, 0, 0.5 or soft).
        metadata: a JSON-able mapping, e.g. ``{"condition": "Regret-Privileged", "source": "..."}``.
    """

    first: Segments
    second: Segments
    labels: NDArray[np.float64]
    """``(N,)``: P(first ≻ second)."""
    metadata: dict[str, Any] = field(default_factory=dict)
    """JSON-able description (condition, source, label model, ...)."""

    def __post_init__(self) -> None:
        if not isinstance(self.first, Segments) or not isinstance(self.second, Segments):
            raise ValueError(
                "PreferenceDataset: first and second must be Segments, got "
                f"{type(self.first).__name__} and {type(self.second).__name__}"
            )
        if len(self.first) != len(self.second):
            raise ValueError(
                f"PreferenceDataset: first has {len(self.first)} segments but second has {len(self.second)}"
            )
        if self.first.length != self.second.length:
            raise ValueError(
                f"PreferenceDataset: segment lengths differ (first L={self.first.length}, "
                f"second L={self.second.length})"
            )
        labels = check_labels(self.labels, "PreferenceDataset labels")
        if labels.shape != (len(self.first),):
            raise ValueError(
                f"PreferenceDataset: expected {len(self.first)} labels (one per pair), got {labels.shape[0]}"
            )
        object.__setattr__(self, "labels", readonly(labels))
        object.__setattr__(self, "metadata", _json_copy(self.metadata, "PreferenceDataset"))

    # ----------------------------------------------------------------- basics
    def __len__(self) -> int:
        return len(self.first)

    @property
    def length(self) -> int:
        """L, the number of transitions per segment."""
        return self.first.length

    def __repr__(self) -> str:
        return f"PreferenceDataset(n={len(self)}, L={self.length}, metadata={self.metadata!r})"

    def subset(
        self, index: slice | Sequence[int] | NDArray[np.integer] | NDArray[np.bool_]
    ) -> PreferenceDataset:
        """The pairs selected by ``index`` (integer indices, a boolean mask ``(N,)`` or a slice)."""
        idx: Any = index
        if not isinstance(index, slice):
            index = np.asarray(index)
            idx = index
            if index.dtype == bool:
                if index.shape != (len(self),):
                    raise ValueError(
                        f"subset: boolean mask must have shape ({len(self)},), got {index.shape}"
                    )
            elif index.size == 0:
                idx = index.astype(np.int64)
            elif not np.issubdtype(index.dtype, np.integer):
                raise ValueError(
                    f"subset: expected integer indices or a boolean mask, got dtype {index.dtype}"
                )
        return PreferenceDataset(self.first[idx], self.second[idx], self.labels[idx], self.metadata)

    @staticmethod
    def concatenate(
        parts: Sequence[PreferenceDataset], metadata: Mapping[str, Any] | None = None
    ) -> PreferenceDataset:
        """Join datasets of equal segment length; ``metadata`` defaults to the parts' metadata if they all
        agree, else ``{"parts": [each part's metadata]}``."""
        parts = list(parts)
        if not parts:
            raise ValueError("concatenate: need at least one dataset")
        lengths = {p.length for p in parts}
        if len(lengths) > 1:
            raise ValueError(f"concatenate: datasets have different segment lengths {sorted(lengths)}")
        if metadata is None:
            metas = [p.metadata for p in parts]
            metadata = metas[0] if all(m == metas[0] for m in metas) else {"parts": metas}
        return PreferenceDataset(
            Segments.concatenate([p.first for p in parts]),
            Segments.concatenate([p.second for p in parts]),
            np.concatenate([p.labels for p in parts]),
            dict(metadata),
        )

    def swapped(self) -> PreferenceDataset:
        """The same preferences with first and second exchanged (labels ``1 − μ``).

        A model whose logit is antisymmetric gives the same loss on both; it is a test oracle, not an
        augmentation (DESIGN §3).
        """
        return PreferenceDataset(self.second, self.first, 1.0 - self.labels, self.metadata)

    def check_mdp(self, n_states: int, n_actions: int) -> None:
        """Raise ``ValueError`` if a state or action index is out of range for an MDP of that size."""
        self.first.check_mdp(n_states, n_actions)
        self.second.check_mdp(n_states, n_actions)

    # ----------------------------------------------------------------- disk
    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to ``path`` (``.npz``, atomically; no pickled objects)."""
        write_npz(
            path,
            format_version=np.array(FORMAT_VERSION, dtype=np.int64),
            first_states=self.first.states,
            first_actions=self.first.actions,
            second_states=self.second.states,
            second_actions=self.second.actions,
            labels=self.labels,
            metadata=np.array([json.dumps(self.metadata, sort_keys=True)]),
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str], *, limits: ReadLimits = DEFAULT_LIMITS) -> PreferenceDataset:
        """Read a dataset written by :meth:`save`, treating the file as hostile (:func:`rlhf.io.read_npz`:
        no pickles, every member a real ``.npy``, sizes bounded before reading, decompression bounded).

        Args:
            limits: the reader's bounds (the defaults fit millions of pairs).

        Raises:
            ValueError: the message names the file, the member and the problem (not an ``.npz`` archive,
                truncated or corrupt, pickled objects, a member that is not ``.npy``, too large, missing
                keys, unknown ``format_version``, wrong shapes or dtypes, ids outside int64, metadata
                that is not a bounded JSON object, labels outside ``[0, 1]``).
            FileNotFoundError: if ``path`` does not exist.
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such preference dataset file")
        arrays = read_npz(path, limits=limits)
        missing = [k for k in _REQUIRED_KEYS if k not in arrays]
        if missing:
            raise ValueError(f"{path}: not a preference dataset, missing keys {missing}")
        version = arrays["format_version"]
        if version.shape != () or version.dtype.kind not in "iu":
            raise ValueError(
                f"{path}: format_version must be an integer scalar, got {version.dtype} {version.shape}"
            )
        if int(version) != FORMAT_VERSION:
            raise ValueError(
                f"{path}: unsupported format_version {int(version)} (this version reads {FORMAT_VERSION})"
            )
        meta_arr = arrays["metadata"]
        if meta_arr.shape != (1,) or meta_arr.dtype.kind != "U":
            raise ValueError(
                f"{path}: metadata must be one JSON string, got {meta_arr.dtype} {meta_arr.shape}"
            )
        # str() cannot fail: read_npz has refused values that are not code points.
        metadata = loads_json(str(meta_arr[0]), f"{path}: metadata")
        if not isinstance(metadata, dict):
            raise ValueError(f"{path}: metadata must be a JSON object, got {type(metadata).__name__}")
        ids = {}
        for key in ("first_states", "first_actions", "second_states", "second_actions"):
            arr = arrays[key]
            if arr.ndim != 2 or arr.dtype.kind not in "iu":
                raise ValueError(f"{path}: {key} must be a 2-D integer array, got {arr.dtype} {arr.shape}")
            ids[key] = check_int_range(arr, f"{path}: {key}", 0, _INT64_MAX)
        try:
            first = Segments(ids["first_states"], ids["first_actions"])
            second = Segments(ids["second_states"], ids["second_actions"])
            return cls(first, second, arrays["labels"], metadata)
        except ValueError as e:
            raise ValueError(f"{path}: {e}") from None

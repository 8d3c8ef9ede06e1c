"""Learning r̂ with the exact regret model: V*_r̂ re-planned at every step, envelope-theorem gradient."""

from __future__ import annotations

from typing import Any, Literal, cast, get_args

import numpy as np
import torch
from numpy.typing import NDArray

from rlhf.learners._exact_step import ExactStatisticsVJP, fast_statistics
from rlhf.learners._gradients import TrainingData
from rlhf.learners._pair_statistics import TablePairs, supports_statistics
from rlhf.learners._second_order import PairDesign, fit_logistic_newton
from rlhf.learners._training import AnalyticStep, AutogradStep, HostStep, data_objective
from rlhf.learners.base import CallbackLike, Features, PreferenceLearner, TrainingDefaults
from rlhf.learners.partial_return import PartialReturnLearner
from rlhf.learners.reward import RewardLearner
from rlhf.models import (
    ExactRegret,
    LinearScore,
    PreferenceData,
    PreferenceModel,
    ScoreModel,
    TabularScore,
)
from rlhf.models.regret import TransitionFormat
from rlhf.planning import DEFAULT_GAMMA
from rlhf.types import MDPArrays, TabularMDP

__all__ = [
    "DEFAULT_WARM_START_ROUNDS",
    "WARM_STARTS",
    "WARM_START_NEWTON_STEPS",
    "ExactRegretLearner",
    "WarmStart",
    "linearised_design",
    "linearised_pairs",
]

WarmStart = Literal["none", "linearised"]
WARM_STARTS: tuple[str, ...] = get_args(WarmStart)
DEFAULT_WARM_START_ROUNDS = 10
"""Cap on the linearised rounds from one start (they stop earlier when the planned policy repeats)."""
WARM_START_NEWTON_STEPS = 3
"""Cap on the Newton steps of one linearised round's convex fit and of each scale fit along a ray
(noiseless labels can be separable: then the optimum is at infinite scale, and the cap bounds how far a
round goes along it). Chosen on generated boards 1000–1019 (300 and 3000 noiseless pairs): 3 steps
gave the lowest scaled return 1.000 over the 40 cells (20 steps: 0.964; the Adam rounds before: 0.996)."""


def linearised_pairs(stats: TablePairs, advantage_basis: torch.Tensor) -> PairDesign:
    """The score difference of every distinct pair per unit of each weight, for the linear table
    ``Â = advantage_basis @ w`` (``advantage_basis (S·A, K)``): rows ``F[first] − F[second]`` with
    ``F (U, K)`` the distinct segments' sums of ``advantage_basis`` rows (absorbing transitions 0)."""
    padded = torch.cat([advantage_basis, advantage_basis.new_zeros(1, advantage_basis.shape[1])])
    return PairDesign(padded[stats.segments].sum(dim=1), stats.first, stats.second)


def linearised_design(stats: TablePairs, advantage_basis: torch.Tensor) -> torch.Tensor:
    """``(R, K)``: :func:`linearised_pairs` as a dense matrix."""
    return linearised_pairs(stats, advantage_basis).dense()


class ExactRegretLearner(RewardLearner[ExactRegret]):
    """Learns r̂ under the regret model with ``V̂ = V*_r̂`` exactly (Eq. 5–6, no policy-set approximation).

    At every step: the exact optimal policy of the current r̂ by policy iteration (warm-started from the
    previous step's), its successor features ψ_V^{π*} held constant, ``V̂ = ψ_V^{π*} · w`` (tabular:
    ``M_{π*} R̂_{π*}``). By the envelope theorem ``V*_w = max_π ψ_V^π · w`` has (sub)gradient
    ``ψ_V^{π*_w}``, so autograd through that gives the exact gradient (:class:`~rlhf.models.ExactRegret`).
    Needs γ < 1.

    Defaults: full-batch Adam, learning rate 0.5 with a 50-step linear warm-up, 500 steps, best-loss
    selection, the ``"linearised"`` warm start for a linear r̂.

    **Warm start** (``warm_start="linearised"``, linear r̂ only). The loss is not convex in w: V*_w is
    a maximum over policies, and gradient descent from zeros can stop in a basin whose optimal policy
    loops (docs/reproduction.md, Fig. 7). Before each :meth:`learn`, from each of two starts — the
    current w (zeros, ``init_params`` or the previous fit) and the partial-return fit of the same pairs
    (:class:`~rlhf.learners.PartialReturnLearner`, a convex problem) — it alternates: plan the optimal
    policy π_k of r̂_{w_k} exactly, then fit w_{k+1} with V̂ = V^{π_k} = ψ^{π_k}·w held linear (a
    logistic regression in w on the pairs' linearised score differences, :func:`linearised_pairs`:
    at most :data:`WARM_START_NEWTON_STEPS` damped Newton steps from w_k, which keeps each round local
    where noiseless labels are separable), until π_k repeats or after ``warm_start_rounds`` rounds.
    Every start and round's result is first moved to the lowest exact loss on its ray c·w (V* is
    positively homogeneous, so the loss along the ray is convex in c). V^{π_k}·w is the
    envelope-theorem linearisation of V*_w at w_k, so a converged fixed point is a stationary point of
    the exact loss. The point with the lowest exact training loss is where the Adam fit begins (its
    loss: ``warm_start_loss_``). The dataset is reduced to its pair statistics once per :meth:`learn`
    for the rounds and the fit. ``"none"`` fits from the current w as before. The defaults were chosen
    on generated boards with seeds 1000–1019, disjoint from every reported experiment
    (docs/models.md, "Exact regret").

    Args:
        mdp: any :class:`~rlhf.types.TabularMDP`.
        features: r̂ linear in the MDP's K features (``"reward"``) or a free table (``"tabular"``).
        gamma: discount of V*, Q* (< 1).
        transition_format: the torch ``P``: ``"auto"``, ``"dense"`` or ``"sparse"``.
        model: an :class:`~rlhf.models.ExactRegret` to fit instead (the arguments above are then ignored).
        init_std: standard deviation of random initial parameters (seeded); 0 = zeros.
        init_params: initial ``w (K,)`` or table ``(S, A)``.
        warm_start: ``"linearised"`` or ``"none"`` (see above); ``None``: ``"linearised"`` for a linear
            r̂ whose parameters are fitted (in the package's own :class:`~rlhf.models.ExactRegret`, whose
            pair statistics the rounds use), else ``"none"``.
        warm_start_rounds: cap on the linearised rounds from each start.
        **kwargs: see :class:`~rlhf.learners.base.PreferenceLearner`.
    """

    def __init__(
        self,
        mdp: TabularMDP | MDPArrays,
        *,
        features: Features = "reward",
        gamma: float = DEFAULT_GAMMA,
        transition_format: TransitionFormat = "auto",
        model: ExactRegret | None = None,
        init_std: float = 0.0,
        init_params: NDArray[np.float64] | None = None,
        warm_start: WarmStart | None = None,
        warm_start_rounds: int = DEFAULT_WARM_START_ROUNDS,
        **kwargs: Any,
    ) -> None:
        if not (0.0 <= gamma < 1.0):
            raise ValueError(
                f"gamma: the exact regret model needs a discount in [0, 1) (policy iteration), got {gamma}"
            )
        if warm_start is not None and warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start: expected None, 'linearised' or 'none', got {warm_start!r}")
        if warm_start_rounds < 1:
            raise ValueError(f"warm_start_rounds: expected >= 1, got {warm_start_rounds}")
        super().__init__(mdp, **kwargs)
        self.init_std = float(init_std)
        self.transition_format: TransitionFormat = transition_format
        if model is None:
            reward = self._build_reward_score(features, init_params, init_std)
            model = ExactRegret(reward, self.arrays, gamma, transition_format)
        self._set_model(model)
        score = self.model.score
        linear = isinstance(score.reward, LinearScore) and self.fit_reward and supports_statistics(score)
        if warm_start == "linearised" and not linear:
            raise ValueError(
                "warm_start='linearised' needs a linear r̂ (features='reward') that is fitted, in the "
                "package's ExactRegret (its rounds run on the pair statistics)"
            )
        self.warm_start: WarmStart = warm_start or ("linearised" if linear else "none")
        self.warm_start_rounds = int(warm_start_rounds)
        self.warm_start_loss_: float | None = None
        self.warm_start_source_: str | None = None
        self._reduced: tuple[PreferenceData, TrainingData] | None = None

    @classmethod
    def training_defaults(cls, score: ScoreModel | None = None) -> TrainingDefaults:
        return TrainingDefaults(learning_rate=0.5, n_steps=500, warmup_steps=50)

    @property
    def gamma(self) -> float:
        return self.model.score.gamma

    @property
    def planning_gamma(self) -> float:
        return self.gamma

    @property
    def reward_score(self) -> LinearScore | TabularScore:
        return self.model.score.reward

    def learn(
        self,
        dataset: PreferenceData,
        callback: CallbackLike = None,
        n_steps: int | None = None,
        log_interval: int | None = None,
    ) -> PreferenceLearner[ExactRegret]:
        """Warm-start w (``warm_start``, see the class), then fit as :meth:`PreferenceLearner.learn`.

        The dataset is reduced to its statistics once, for the warm start and the fit."""
        data = self._data(dataset, fit=True)
        if isinstance(data, TablePairs):
            data = fast_statistics(data)
        self._reduced = (dataset, data)
        try:
            if self.warm_start == "linearised":
                stats = data if isinstance(data, TablePairs) else self._data(dataset)
                assert isinstance(stats, TablePairs)
                self._linearised_warm_start(dataset, stats)
            return super().learn(dataset, callback, n_steps, log_interval)
        finally:
            self._reduced = None

    def _data(self, dataset: PreferenceData, fit: bool = False) -> TrainingData:
        """The reduction :meth:`learn` made of ``dataset`` while it runs, else as the base class."""
        if fit and self._reduced is not None and self._reduced[0] is dataset:
            return self._reduced[1]
        return super()._data(dataset, fit)

    def _make_step(
        self, pairs: TrainingData, params: list[torch.nn.Parameter]
    ) -> tuple[AnalyticStep | HostStep | AutogradStep, torch.optim.lr_scheduler.LambdaLR | None]:
        """The base class's step, with :class:`ExactStatisticsVJP` where it applies (a linear r̂ fitted
        by Adam with the hand-derived gradient on statistics that gather: the same numbers, fewer passes)."""
        score = self.model.score
        fast = (
            self.optimizer_name == "adam"
            and self.gradient == "auto"
            and isinstance(pairs, TablePairs)
            and not pairs.uses_matrix
            and type(score) is ExactRegret
            and type(score.reward) is LinearScore
        )
        if not fast:
            return super()._make_step(pairs, params)
        assert isinstance(pairs, TablePairs)
        model = cast("PreferenceModel[ScoreModel]", self.model)
        step = AnalyticStep(
            model, pairs, ExactStatisticsVJP(score, pairs), params, settings=self._step_settings()
        )
        return step, None

    # ------------------------------------------------------------------ the linearised warm start
    def _exact_loss(self, stats: TablePairs, w: torch.Tensor) -> tuple[float, NDArray[np.int64]]:
        """Set w; the exact training loss there and the optimal actions it planned."""
        score = self.reward_score
        assert isinstance(score, LinearScore)
        model = cast("PreferenceModel[ScoreModel]", self.model)
        with torch.no_grad():
            score.weights.copy_(w)
            loss = float(data_objective(model, stats, self.weight_decay)[0])
        acts = self.model.score.optimal_actions
        assert acts is not None
        return loss, acts.copy()

    def _best_on_ray(
        self, stats: TablePairs, w: torch.Tensor
    ) -> tuple[float, NDArray[np.int64], torch.Tensor]:
        """The lowest exact loss on the ray ``c · w`` (``c > 0``), its optimal actions and that point.

        ``V*`` is positively homogeneous in r̂, so the policy is the same along the ray and the pairs'
        logits are ``c · z(w)``: the exact loss along it is a convex function of ``c`` alone, minimised
        here by the same bounded Newton fit (one weight; separable logits let ``c`` grow by at most
        :data:`WARM_START_NEWTON_STEPS` steps)."""
        score = self.reward_score
        assert isinstance(score, LinearScore)
        model = cast("PreferenceModel[ScoreModel]", self.model)
        with torch.no_grad():
            score.weights.copy_(w)
            loss_t, logits = data_objective(model, stats, self.weight_decay)
        acts = self.model.score.optimal_actions
        assert acts is not None
        loss = float(loss_t)
        one = torch.ones(1, dtype=torch.float64, device=w.device)
        fit = fit_logistic_newton(
            logits[:, None], stats.labels, one, scale=1.0, weight_decay=self.weight_decay * float(w @ w),
            max_iter=WARM_START_NEWTON_STEPS,
        )  # fmt: skip
        c = float(fit.weights[0])
        if not (c > 0 and fit.loss < loss):
            return loss, acts.copy(), w
        return fit.loss, acts.copy(), w * c

    def _fixed_policy_fit(self, stats: TablePairs, acts: NDArray[np.int64], w: torch.Tensor) -> torch.Tensor:
        """The regret fit with V̂ = ψ^π·w for the deterministic π = ``acts`` (convex in w), from ``w``:
        a logistic regression on the pairs' linearised score differences (bounded Newton)."""
        design = linearised_pairs(stats, self.model.score.linearised_advantage(acts))
        fit = fit_logistic_newton(
            design, stats.labels, w, scale=self.beta, weight_decay=self.weight_decay,
            max_iter=WARM_START_NEWTON_STEPS,
        )  # fmt: skip
        return fit.weights

    def _partial_return_start(self, dataset: PreferenceData) -> torch.Tensor:
        pr = PartialReturnLearner(
            self.arrays, features="reward", beta=self.beta, weight_decay=self.weight_decay,
            seed=self.seed, device=self.device, num_threads=self.num_threads,
        )  # fmt: skip
        pr.learn(dataset)
        return torch.as_tensor(pr.weights, dtype=torch.float64, device=self.device)

    def _linearised_warm_start(self, dataset: PreferenceData, stats: TablePairs) -> None:
        """Leave w at the lowest-exact-loss point of the linearised rounds from both starts."""
        score = self.reward_score
        assert isinstance(score, LinearScore)
        current = score.weights.detach().clone()
        starts = (("current", current), ("partial_return", self._partial_return_start(dataset)))
        best: tuple[float, torch.Tensor, str] | None = None
        previous_threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            for name, w in starts:
                seen: set[bytes] = set()
                for _ in range(self.warm_start_rounds + 1):
                    loss, acts, w = self._best_on_ray(stats, w)
                    if best is None or loss < best[0]:
                        best = (loss, w, name)
                    if acts.tobytes() in seen or len(seen) == self.warm_start_rounds:
                        break
                    seen.add(acts.tobytes())
                    w = self._fixed_policy_fit(stats, acts, w)
            assert best is not None
            self._exact_loss(stats, best[1])
        finally:
            torch.set_num_threads(previous_threads)
        self.warm_start_loss_, self.warm_start_source_ = best[0], best[2]

    def values(self) -> NDArray[np.float64]:
        """``(S,)``: V*_r̂ under the current parameters."""
        return self.model.score.values().cpu().numpy()

    def advantage_matrix(self) -> NDArray[np.float64]:
        """``(S, A)``: ``A*_r̂ = r̂ + γ P V*_r̂ − V*_r̂`` (−regret per transition)."""
        with torch.no_grad():
            return self.model.score.advantage_table().cpu().numpy()

    def _config(self) -> dict[str, Any]:
        return {
            **super()._config(),
            **self._reward_config(),
            "gamma": self.gamma,
            "transition_format": self.transition_format,
            "init_std": self.init_std,
            "warm_start": self.warm_start,
            "warm_start_rounds": self.warm_start_rounds,
        }

"""The confidence-gated log-odds map update (the paper's Eq. 10, implemented for real).

Every prior-map point ``j`` keeps the log-odds ``l_j`` of the hypothesis "this point is gone".
It starts at the prior ``l_0 = logit(prior)``. A frame that observes the point with probability
``p_t`` of "gone" and cross-visibility confidence ``c_t`` updates it as

    l_j <- clamp(l_j + logit(p_t) - l_0, l_min, l_max)     only where c_t > tau_map,

and leaves it untouched otherwise. The paper writes the "otherwise" branch as ``l_0``; read
literally that would forget all earlier evidence every time a point is occluded, which is not a
recursive filter, so here an unconfident observation is simply no observation. Points that no
scan ever covered keep ``l_0``; at the end a point is removed when its posterior passes 0.5
(``l_j > 0``), so with ``prior <= 0.5`` a never-observed point is always kept.

Clamping (``l_min``/``l_max``) bounds how sure the filter can get, so that a point that looked gone
for a while can come back after contrary evidence (the standard OctoMap trick).

Observation bounds (``obs_min``/``obs_max``, OctoMap's bounded inverse sensor model): ``p_t`` is
clipped to ``[obs_min, obs_max]`` before its logit, so one frame moves ``l_j`` by at most
``logit(obs_max) - l_0`` towards "gone" and ``l_0 - logit(obs_min)`` towards "kept". Consecutive
scans are far from independent observations (the same place seen from nearly the same pose), and
a detector's errors need not be symmetric: the learned one calls a gone point "present" far more
often than it calls a static point "gone" (docs/model-card.md, "Decision thresholds, map-update
bounds and evidence fusion"), so its recommended bounds make a "present" vote much weaker than a
"gone" vote. The defaults (0, 1) leave observations as they are. The options are
:class:`~chamelion_cli.detect.config.MapUpdateConfig` (defined beside DetectConfig, re-exported here).
"""

from __future__ import annotations

import numpy as np

from chamelion_cli.detect.config import MapUpdateConfig

__all__ = ["LogOddsMap", "MapUpdateConfig", "logit", "sigmoid"]

# Observations are clipped to [EPS, 1-EPS] before the logit so a detector that says exactly 0 or 1
# cannot produce an infinite step.
_EPS = 1e-4


def logit(p: np.ndarray | float) -> np.ndarray:
    """log(p / (1 - p)) with p clipped away from 0 and 1."""
    q = np.clip(np.asarray(p, dtype=np.float64), _EPS, 1.0 - _EPS)
    return np.log(q / (1.0 - q))


def sigmoid(x: np.ndarray | float) -> np.ndarray:
    """The inverse of :func:`logit`."""
    return 1.0 / (1.0 + np.exp(-np.asarray(x, dtype=np.float64)))


class LogOddsMap:
    """Per-point log-odds of "gone" over a prior map of ``num_points`` points."""

    def __init__(self, num_points: int, config: MapUpdateConfig | None = None) -> None:
        self.config = config or MapUpdateConfig()
        self.l0 = float(logit(self.config.prior))
        # float32 halves the memory of a multi-million-point map; the steps are far above its precision.
        self.log_odds = np.full(int(num_points), self.l0, dtype=np.float32)
        self.num_updates = np.zeros(int(num_points), dtype=np.uint16)

    def __len__(self) -> int:
        return int(self.log_odds.shape[0])

    def update(
        self,
        indices: np.ndarray,
        p_removed: np.ndarray,
        confidence: np.ndarray,
        *,
        weight: float = 1.0,
        tau: float | None = None,
        bounds: tuple[float, float] | None = None,
    ) -> int:
        """Fold one frame's observations of the map points ``indices`` in; returns how many counted.

        ``indices`` must be unique within one call (one observation per point per frame). A second
        source of evidence for the same frame is a second call: ``weight`` scales its log-odds step,
        ``tau`` and ``bounds`` replace the config's gate and observation bounds for that call.
        """
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size == 0:
            return 0
        p = np.asarray(p_removed, dtype=np.float64)
        c = np.asarray(confidence, dtype=np.float64)
        if p.shape != idx.shape or c.shape != idx.shape:
            raise ValueError("indices, p_removed and confidence must have the same shape")
        gate = c > (self.config.tau_map if tau is None else tau)
        if not gate.any():
            return 0
        idx = idx[gate]
        lo, hi = (self.config.obs_min, self.config.obs_max) if bounds is None else bounds
        step = logit(np.clip(p[gate], lo, hi)) - self.l0
        if weight != 1.0:
            step = weight * step
        new = self.log_odds[idx].astype(np.float64) + step
        if self.config.clamp_min is not None or self.config.clamp_max is not None:
            new = np.clip(new, self.config.clamp_min, self.config.clamp_max)
        self.log_odds[idx] = new
        # saturating counter: uint16 is enough to say "observed" and roughly how often.
        cnt = self.num_updates[idx]
        self.num_updates[idx] = np.where(cnt < np.iinfo(np.uint16).max, cnt + 1, cnt)
        return int(idx.size)

    def posterior(self) -> np.ndarray:
        """P(gone) per map point, float32."""
        return sigmoid(self.log_odds).astype(np.float32)

    def removed(self) -> np.ndarray:
        """Boolean mask of the points whose posterior passes 0.5."""
        return self.log_odds > 0.0

    def observed(self) -> np.ndarray:
        """Boolean mask of the points that received at least one gated observation."""
        return self.num_updates > 0

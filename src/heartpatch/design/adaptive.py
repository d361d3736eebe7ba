"""The sampling loop of a design: an initial space-filling design, then adaptive batches until the surrogates'
cross-validated error is below the tolerance or the run budget is spent.

The loop is independent of what a point costs: ``evaluate(X, kind, round)`` (``kind`` one string, or one per row
for the verification runs of :func:`heartpatch.design.runner.run_design`) returns a :class:`Point` per row of
physical inputs X (a real coupled run through the study runner in :mod:`heartpatch.design.runner`, an analytic
function in the tests). Each round:

1. fit a Gaussian process per output (:class:`heartpatch.design.surrogate.Surrogate`) on the finished points;
2. stop with "tolerance" when every output's relative LOO error (LOO RMSE / observed range) is at most
   ``sampling.tolerance``, or with "budget" when ``sampling.budget`` points have been run;
3. otherwise pick ``batch`` new points among a fresh scrambled Sobol' candidate set by maximum predictive
   uncertainty, summed over the outputs in units of each output's range, one at a time with the kriging
   believer (each pick is added to every GP at its predicted mean, which lowers the variance around it, so a
   batch spreads out);
4. before the new points join the fit, the current surrogates predict them: the *held-out* error of that round.

Deterministic: the same design and the same results give the same points (seeded samples and GP restarts), so a
re-run finds every point it already ran in the study runner's cache.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from heartpatch.design.sampling import design_points
from heartpatch.design.surrogate import Surrogate, held_out_errors
from heartpatch.errors import HeartpatchError

TRAINING = ("initial", "adaptive")


class DesignError(HeartpatchError):
    """A design cannot go on (e.g. too few of its points finished to fit a surrogate)."""

    exit_code = 1


@dataclass
class Point:
    """One evaluated point: its inputs ``x``, what it is for (``kind``: initial, adaptive, verify, check), its
    outputs ``y`` with numerical uncertainties ``u`` (None where unknown) or why it failed."""

    x: list[float]
    kind: str
    round: int
    name: str = ""
    label: str = ""
    state: str = "done"
    y: dict = field(default_factory=dict)
    u: dict = field(default_factory=dict)
    message: str = ""

    def as_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> Point:
        return cls(**d)


@dataclass
class History:
    """Every point run and every round's fit: its quality, held-out errors and what the loop decided."""

    points: list[Point] = field(default_factory=list)
    rounds: list[dict] = field(default_factory=list)
    stop: str = ""

    def training(self) -> list[Point]:
        return [p for p in self.points if p.kind in TRAINING]

    def as_dict(self) -> dict:
        return {"points": [p.as_dict() for p in self.points], "rounds": self.rounds, "stop": self.stop}

    @classmethod
    def from_dict(cls, d: dict) -> History:
        return cls([Point.from_dict(p) for p in d["points"]], d.get("rounds", []), d.get("stop", ""))


def training_data(points: list[Point], outputs: list[str]):
    """(X, {output: y}, {output: u}) of the finished points (NaN where an output is missing; u 0 if unknown)."""
    done = [p for p in points if p.state == "done"]
    X = np.array([p.x for p in done], dtype=float)
    Y = {o: np.array([np.nan if p.y.get(o) is None else p.y[o] for p in done], dtype=float) for o in outputs}
    U = {o: np.array([p.u.get(o) or 0.0 for p in done], dtype=float) for o in outputs}
    return X, Y, U


def fit_surrogate(space, points: list[Point], outputs: list[str], seed: int = 0) -> Surrogate:
    """The surrogates of ``outputs`` fitted on the finished training points; DesignError with fewer than 2."""
    X, Y, U = training_data([p for p in points if p.kind in TRAINING], outputs)
    short = [o for o in outputs if len(X) == 0 or np.isfinite(Y[o]).sum() < 2]
    if short:
        n = len(X)
        raise DesignError(
            f"{n} training point(s) finished: too few to fit a surrogate of {', '.join(short)} (>= 2 needed); "
            "see the failed points' messages"
        )
    return Surrogate(space, X, Y, U, seed=seed)


def pick_batch(surrogate: Surrogate, space, k: int, candidates: int, seed: int) -> np.ndarray:
    """``k`` new points of largest summed normalised predictive sd, by the kriging believer (module docstring)."""
    C = design_points(space, candidates, "sobol", seed)
    Cu = space.to_unit(C)
    models = dict(surrogate.models)
    ranges = {n: float(np.ptp(m.y)) or 1.0 for n, m in models.items()}
    chosen = []
    for _ in range(k):
        score = np.zeros(len(C))
        for n, m in models.items():
            _, sd = m.predict(Cu, return_std=True)
            score += sd / ranges[n]
        if chosen:
            score[chosen] = -np.inf
        i = int(np.argmax(score))
        chosen.append(i)
        models = {n: m.believe(Cu[i : i + 1]) for n, m in models.items()}
    return C[chosen]


def run_adaptive(
    space,
    outputs: list[str],
    evaluate: Callable[[np.ndarray, str, int], list[Point]],
    sampling,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> tuple[History, Surrogate]:
    """The loop of the module docstring; returns the history and the final surrogate."""
    log = log or (lambda s: None)
    hist = History()
    X0 = design_points(space, sampling.initial, sampling.method, seed)
    log(f"initial design: {len(X0)} points ({sampling.method})")
    hist.points += evaluate(X0, "initial", 0)
    rnd = 0
    while True:
        sur = fit_surrogate(space, hist.points, outputs, seed)
        quality = {n: q.as_dict() for n, q in sur.quality().items()}
        n_run = len(hist.training())
        worst = max(q["relative"] for q in quality.values())
        record = {"round": rnd, "points": n_run, "quality": quality, "worst_relative": worst}
        log(f"round {rnd}: {n_run} points, worst relative LOO error {worst:.3g} (tolerance {sampling.tolerance:g})")
        if worst <= sampling.tolerance:
            hist.stop = "tolerance"
        elif n_run >= sampling.budget:
            hist.stop = "budget"
        if hist.stop:
            record["decision"] = hist.stop
            hist.rounds.append(record)
            return hist, sur
        rnd += 1
        k = min(sampling.batch, sampling.budget - n_run)
        Xn = pick_batch(sur, space, k, sampling.candidates, seed + 1000 + rnd)
        new = evaluate(Xn, "adaptive", rnd)
        Xd, Yd, _ = training_data(new, outputs)
        record["decision"] = f"add {k} point(s)"
        record["held_out_next"] = held_out_errors(sur, Xd, Yd) if len(Xd) else {}
        hist.rounds.append(record)
        hist.points += new

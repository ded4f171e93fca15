"""The topology-optimisation loop: analysis, cost, volume constraints, MMA or NLopt.

``optimize(scene, x0, settings)`` iterates

1. the analysis of :mod:`fem.analysis` (Darcy solve, elastic solve, adjoints);
2. the cost of :mod:`fem.physics.costs` and its gradient, scaled by
   ``1 / max(sum |term_0|, |cost_k|)`` (the initial size of its terms, or, for
   the own MMA, the current cost once it has grown past it: a cost such as
   ``-delta / SE`` can grow by orders of magnitude, and unscaled it would drown
   the volume constraints in MMA's subproblem; NLopt's CCSA compares costs
   across evaluations, so its scale stays the initial one);
3. one volume constraint per material variable, ``mean(r_k) / limit_k - 1 <= 0``;
4. one step of the optimiser (``Settings.optimizer``): the own MMA
   (:mod:`fem.optim.mma`) inside the move limit, or NLopt's CCSA
   (:mod:`fem.optim.nlopt_mma`), whose inner iterations (rejected trial points)
   are iterations here, one analysis each,

until it converges (status ``converged``): the mean design change of a step
falls below ``mean_change_tol``, or its largest change below ``change_tol``
(the own MMA; NLopt stops itself when every variable changes by less than
``1e-2 * change_tol`` or the cost by less than 1e-6, relative), or the cost
has settled, every cost of the last ``cost_window``
iterations within ``cost_tol`` (relative) of the last one, with the volume
constraints met; or until a stopping rule fires:

* ``max_iter``: the iteration cap;
* ``stalled``: the best cost improved by less than ``stall_rel`` (relative)
  over the last ``stall_window`` iterations;
* ``diverged``: the cost rose for ``diverge_window`` iterations in a row
  and stands above the initial cost;
* ``failed``: a value or gradient is not finite, or a linear solve missed
  its tolerance (the reason says which), or the result is no better than
  its start (one half of the paper's "failed to converge and returned the
  initial topology"; :func:`fem.output.run_folder.paper_terms` adds the
  other, a topology that hardly changed).

Both optimisers run through the same bookkeeping (:class:`_Run`): every
analysis the optimiser asks for is checked for failure, and once it asks for
the next design the iteration gets its history row, its progress line, the
stopping rules and, every ``checkpoint_every`` iterations, a checkpoint; the
optimiser's step is the only difference. The design returned is analysed and
checked once more (:func:`_finish`).

With ``out_dir`` the loop writes a checkpoint every ``checkpoint_every``
iterations (atomically); calling ``optimize`` again on the same folder with
the same scene and settings resumes from it and ends with the same design as
an uninterrupted run (for the own MMA: NLopt keeps its state to itself, so an
NLopt run writes no checkpoint and starts over).
A run that stopped at its iteration cap continues when called again with a
larger ``max_iter`` (``gripforge optimize ... --max-iter N`` on the same
folder), to the design an uninterrupted run with that cap ends with.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from fem.analysis import Evaluation, Model
from fem.errors import FemError
from fem.optim.interface import Optimizer
from fem.optim.mma import MMA
from fem.output.io import atomic_save_npz, read_npz
from fem.output.progress import Progress
from fem.physics.costs import COSTS, DEFAULT_PENALTY_WEIGHT, CostFunction, power_in_model_units
from fem.scene import Scene

OPTIMIZERS = ("mma", "nlopt_mma", "nlopt_ccsaq")

#: The end of the message about a checkpoint that cannot be read.
CORRUPT_CHECKPOINT_FIX = ("the run cannot be resumed from it: start it over with --overwrite (or delete the "
                          "checkpoint), or give a new --out")
STATUSES = ("converged", "max_iter", "stalled", "diverged", "failed")


def default_cost(scene: Scene) -> str:
    """The cost a scene gets when none is given: what its model can evaluate.

    ``'lin'`` (the paper's linear energy-loss penalty) for a scene with an ``[output]`` edge and a
    ``[darcy]`` model, ``'unpen'`` (``-delta / SE^(1/n)``) with an output but no Darcy model,
    ``'compliance'`` (minimum strain energy) without an output edge.
    """
    if scene.output is None:
        return "compliance"
    return "lin" if scene.darcy is not None else "unpen"


@dataclass(frozen=True)
class Settings:
    """Optimiser settings (every field can be given in a settings TOML's ``[optimize]`` table).

    Parameters
    ----------
    cost : {'compliance', 'unpen', 'lin', 'exp'}
    n : float
        Strain-energy exponent of the cost (> 0, any real).
    A, B, E_id : float, str or None
        Penalty parameters; None resolves them automatically (:mod:`fem.physics.costs`). ``B`` and ``E_id``
        are energy-loss rates: a number is in the Darcy model's units (MPa mm^3/s = 1e-9 W), a string such as
        ``'1 W'`` is in watts and is converted on construction (:func:`fem.physics.costs.power_in_model_units`).
    penalty_weight : float
        Weight of the automatic penalty against ``|phi_unpen|`` at the start (:mod:`fem.physics.costs`).
    optimizer : {'mma', 'nlopt_mma', 'nlopt_ccsaq'}
    max_iter : int
    move : float
        MMA move limit as a fraction of the variable range, in (0, 1].
    change_tol : float
        Converged when the largest change of a variable in a step, ``max |x_{k+1} - x_k|``, is below
        ``change_tol``. Under a move limit of 0.1 a few variables keep moving the whole limit in every
        iteration of a gripper run (measured: 0.094-0.1 at every iteration of 300, docs/method.md), so this
        rule does not fire there; ``mean_change_tol`` is the one that does.
    mean_change_tol : float
        Converged when the mean change of a variable in a step, ``mean |x_{k+1} - x_k|``, is below
        ``mean_change_tol`` (default 1e-4, 0.1 % of the default move limit; 0 switches the rule off, as runs
        made before it existed had it).
    cost_tol, cost_window : float, int
        Converged when the last ``cost_window`` costs all lie within
        ``cost_tol * |cost|`` of the last one (and the volumes are met).
    checkpoint_every : int
        Iterations between checkpoints in the run folder.
    stall_window, stall_rel : int, float
        Stalled when the best cost improved by less than ``stall_rel * |best|``
        over the last ``stall_window`` iterations.
    diverge_window : int
        Diverged when the cost rose this many iterations in a row above the initial cost.
    inner_maxeval, dual_ftol_rel : int, float
        NLopt's inner-iteration cap and dual tolerance (NLopt methods only).
    seed : int
        Recorded with the run (the loop itself draws no random numbers).
    """

    cost: str = "lin"
    n: float = 1.0
    A: float | None = None
    B: float | str | None = None
    E_id: float | str | None = None
    penalty_weight: float = DEFAULT_PENALTY_WEIGHT
    optimizer: str = "mma"
    max_iter: int = 200
    move: float = 0.1
    change_tol: float = 0.01
    mean_change_tol: float = 1e-4
    cost_tol: float = 1e-3
    cost_window: int = 10
    checkpoint_every: int = 10
    stall_window: int = 40
    stall_rel: float = 1e-4
    diverge_window: int = 15
    inner_maxeval: int = 10
    dual_ftol_rel: float = 1e-6
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("B", "E_id"):  # a power in watts ('1 W') becomes the model's units here
            value = getattr(self, name)
            if isinstance(value, str):
                object.__setattr__(self, name, power_in_model_units(f"optimize.{name}", value))
        if self.cost not in COSTS:
            raise FemError(f"optimize.cost must be one of {COSTS}, got {self.cost!r}")
        if not (isinstance(self.n, (int, float)) and np.isfinite(self.n) and self.n > 0):
            raise FemError(f"optimize.n must be a positive real number (paper: 1, 2, 4), got {self.n!r}")
        CostFunction(self.cost, self.n, self.A, self.B, self.E_id,
                     penalty_weight=self.penalty_weight)  # validates n, A, B, E_id and the weight
        if self.optimizer not in OPTIMIZERS:
            raise FemError(f"optimize.optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if isinstance(self.move, bool) or not (isinstance(self.move, (int, float)) and 0 < self.move <= 1):
            raise FemError(f"optimize.move must lie in (0, 1] (a fraction of the variable range), got {self.move}")
        for name in ("max_iter", "checkpoint_every", "stall_window", "diverge_window", "inner_maxeval", "cost_window"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise FemError(f"optimize.{name} must be a positive integer, got {value!r}")
        for name in ("change_tol", "cost_tol", "stall_rel", "dual_ftol_rel"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise FemError(f"optimize.{name} must be a positive finite number, got {value!r}")
        mean_tol = self.mean_change_tol
        if isinstance(mean_tol, bool) or not (isinstance(mean_tol, (int, float)) and math.isfinite(mean_tol)
                                              and mean_tol >= 0):
            raise FemError(f"optimize.mean_change_tol must be a finite number >= 0 (0: the rule off), got {mean_tol!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise FemError(f"optimize.seed must be an integer, got {self.seed!r}")

    @classmethod
    def from_dict(cls, data: dict, where: str = "optimize") -> Settings:
        """Strictly build settings from a table (:class:`fem.config.ConfigTable`: unknown keys, wrong types
        and non-finite numbers are errors naming the key; an integer is read as a float where one is due)."""
        from fem.config import ConfigTable

        table = ConfigTable(data, where, FemError)
        fields = cls.__dataclass_fields__
        table.check(set(fields))
        kinds = {"float": float, "float | None": (float, type(None)), "float | str | None": (float, str, type(None)),
                 "int": int, "str": str}  # None: from JSON
        return cls(**{name: table.get(name, kinds[str(f.type)]) for name, f in fields.items() if name in table.data})

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class Design:
    """The outcome of :func:`optimize`.

    Attributes
    ----------
    x : array, shape (m, nel)
        Design variables.
    evaluation : Evaluation
        The analysis of ``x``.
    status, reason : str
        One of :data:`STATUSES`, and why.
    iterations : int
        Iterations done (one analysis each, NLopt's inner iterations included).
    seconds : float
        Wall time, including earlier sessions of a resumed run.
    cost : CostFunction
        The cost with its resolved parameters.
    cost_value, initial_cost : float
        Final and initial cost.
    history : list of dict
        One row per iteration: the design it analysed (cost, SE, D, EL, ``SE_struct`` the strain energy
        without the output spring's share, volume fractions, largest constraint), ``change`` and
        ``mean_change``, the largest and the mean absolute change of a variable from that design to the next
        one the optimiser analysed (for MMA its step), and ``seconds``, the wall time of the iteration.
    already_finished : bool
        True when ``out_dir`` held a finished run's checkpoint, so no iteration was done.
    """

    x: np.ndarray
    evaluation: Evaluation
    status: str
    reason: str
    iterations: int
    seconds: float
    cost: CostFunction
    cost_value: float
    initial_cost: float
    history: list[dict] = field(default_factory=list)
    already_finished: bool = False


#: Settings added after runs were recorded, with the value those runs ran under: a record that lacks such a key
#: is the same run as one that holds it at this value (checkpoints, run folders, the surrogate's level keys).
SETTINGS_ADDED = {"mean_change_tol": 0.0}


def comparable_settings(settings: dict) -> dict:
    """``settings`` (a dict) without the keys that sit at the value older records ran under (:data:`SETTINGS_ADDED`),
    so that it compares equal with such a record."""
    return {k: v for k, v in settings.items() if not (k in SETTINGS_ADDED and v == SETTINGS_ADDED[k])}


def run_fingerprint(scene: Scene, settings: Settings, x0: np.ndarray) -> str:
    """What a checkpoint must match to be resumed: scene, settings and start, but not the iteration cap.

    ``max_iter`` only decides when the loop stops, so a run that reached its cap continues with a
    larger one (:meth:`_Loop.load`) to the design an uninterrupted run with that cap ends with.
    """
    fields = comparable_settings({k: v for k, v in settings.as_dict().items() if k != "max_iter"})
    blob = json.dumps({"scene": scene.raw, "settings": fields}, sort_keys=True, default=str)
    h = hashlib.sha256(blob.encode())
    h.update(np.ascontiguousarray(x0).tobytes())
    return h.hexdigest()[:16]


class _AnalysisFailedError(Exception):
    """An analysis inside the loop missed its tolerance (reported as status 'failed', not raised)."""

    def __init__(self, evaluation: Evaluation, reason: str) -> None:
        super().__init__(reason)
        self.evaluation = evaluation
        self.reason = reason


class _Loop:
    """State of one optimisation, checkpointable."""

    def __init__(self, scene: Scene, x0: np.ndarray, settings: Settings, model: Model) -> None:
        self.scene, self.settings, self.model = scene, settings, model
        self.x0 = x0
        self.m, self.nel = x0.shape
        self.limits = scene.limits
        closing = scene.output.closing_sign if scene.output is not None else 1.0
        output_scale = scene.output.cost_scale(scene.grid) if scene.output is not None else 1.0
        self.cost = CostFunction(settings.cost, settings.n, settings.A, settings.B, settings.E_id, closing,
                                 settings.penalty_weight, output_scale)
        # raa0: the curvature floor relative to a cost scaled to O(1) (TOPress scales to 1000 with raa0 = 1e-5)
        self.mma = MMA(x0.size, self.m, 0.0, 1.0, move=settings.move, raa0=1e-8)
        self.x = x0.copy()
        self.iteration = 0
        self.history: list[dict] = []
        self.scale = 1.0
        self.initial_cost = np.nan
        self.seconds_before = 0.0
        self.finished: tuple[str, str] | None = None

    # --- checkpoints --------------------------------------------------------------
    def save(self, path: Path, fingerprint: str, seconds: float, finished: tuple[str, str] | None = None) -> None:
        state = {f"mma_{k}": np.asarray(v) for k, v in self.mma.state_dict().items()}
        solver_state, last_u = self.model.solver_state()
        atomic_save_npz(
            path, x=self.x, iteration=np.array(self.iteration), scale=np.array(self.scale),
            finished=np.array(json.dumps(finished)),
            initial_cost=np.array(self.initial_cost), seconds=np.array(seconds),
            history=np.array(json.dumps(self.history)), cost=np.array(json.dumps(self.cost.parameters())),
            fingerprint=np.array(fingerprint), solver_state=np.array(json.dumps(solver_state)), warm_start_u=last_u,
            **state,
        )

    def load(self, path: Path, fingerprint: str) -> bool:
        """Resume from the checkpoint at ``path``; False when it belongs to another scene, settings or start.

        A checkpoint that cannot be read (truncated, corrupt, missing entries) is a :class:`FemError`
        saying so and how to start over: resuming from it is impossible, and silently starting over
        would hide that the run folder is damaged.
        """
        def corrupt(problem: str) -> FemError:
            return FemError(f"checkpoint {path}: {problem}; {CORRUPT_CHECKPOINT_FIX}")

        data = read_npz(path, "checkpoint", fix=CORRUPT_CHECKPOINT_FIX)
        try:
            if str(data["fingerprint"]) != fingerprint:
                return False
            state = {k[4:]: data[k] for k in data if k.startswith("mma_")}
            x = np.array(data["x"], dtype=float)
            if x.shape != self.x0.shape or not np.all(np.isfinite(x)):
                raise ValueError(f"design of shape {x.shape}, the scene needs {self.x0.shape}")
            iteration = int(data["iteration"])
            scale = float(data["scale"])
            initial_cost = float(data["initial_cost"])
            seconds = float(data["seconds"])
            history = json.loads(str(data["history"]))
            cost = CostFunction(**json.loads(str(data["cost"])))
            finished = json.loads(str(data["finished"]))
            self.mma.load_state_dict(state)
            if "solver_state" in data:  # checkpoints written before the solver state was recorded lack it
                self.model.load_solver_state(json.loads(str(data["solver_state"])),
                                             np.asarray(data["warm_start_u"], dtype=float))
        except (KeyError, ValueError, TypeError) as exc:
            raise corrupt(f"corrupt entries ({type(exc).__name__}: {exc})") from None
        self.x, self.iteration, self.scale, self.initial_cost = x, iteration, scale, initial_cost
        self.seconds_before, self.history, self.cost = seconds, history, cost
        self.finished = tuple(finished) if finished else None
        if self.finished and self.finished[0] == "max_iter" and self.iteration < self.settings.max_iter:
            self.finished = None  # stopped by a smaller cap: continue to the new one
        return True

    # --- one evaluation -----------------------------------------------------------
    def evaluate(self, x: np.ndarray) -> tuple[Evaluation, float, np.ndarray]:
        ev = self.model.evaluate(x, gradients=self.cost.gradients)
        value, grad = self.cost.value_and_gradient(ev)
        return ev, value, grad

    def constraints(self, ev: Evaluation) -> tuple[np.ndarray, np.ndarray]:
        fval = ev.volume_fractions / self.limits - 1.0
        dfdx = np.zeros((self.m, self.m * self.nel))
        gv = ev.gradients["volume"]
        for k in range(self.m):
            dfdx[k, k * self.nel:(k + 1) * self.nel] = gv[k] / self.limits[k]
        return fval, dfdx


def _start_cost(loop: _Loop) -> None:
    """Resolve automatic cost parameters at the start design and fix the objective scale."""
    model, cost = loop.model, loop.cost
    if cost.needs_output and loop.scene.output is None:
        raise FemError(f"cost {cost.kind!r} needs an [output] edge in the scene; use cost = 'compliance'")
    if cost.needs_energy_loss and loop.scene.darcy is None:
        raise FemError(f"cost {cost.kind!r} penalises energy loss, which needs a [darcy] model in the scene")
    ev0 = model.evaluate(loop.x0, gradients=())
    if not ev0.converged:
        raise _AnalysisFailedError(ev0, f"the analysis of the initial design failed: {ev0.reason}")
    sealed = model.energy_loss(np.ones_like(loop.x0)) if cost.needs_energy_loss and cost.E_id is None else None
    # the automatic penalty is scaled at the scene's uniform design, so every start on a scene gets the same A, B
    reference = model.evaluate(loop.scene.uniform_design(), gradients=()) if cost.needs_energy_loss else None
    if reference is not None and not reference.converged:
        raise _AnalysisFailedError(reference,
                                   f"the analysis of the uniform reference design failed: {reference.reason}")
    loop.cost = cost.resolve(ev0, sealed, reference)
    loop.initial_cost = float(loop.cost.value_and_gradient(_with_zero_gradients(ev0, loop.cost))[0])
    magnitude = loop.cost.magnitude(ev0)
    if not (np.isfinite(magnitude) and magnitude > 0):
        raise FemError(f"the initial design gives a cost of no size ({magnitude!r}); is the scene loaded?")
    loop.scale = 1.0 / magnitude


def _with_zero_gradients(ev: Evaluation, cost: CostFunction) -> Evaluation:
    zeros = {name: np.zeros_like(ev.r) for name in ("strain_energy", "output_displacement", "energy_loss", "volume")}
    return replace(ev, gradients=zeros)


def optimize(
    scene: Scene,
    x0: np.ndarray,
    settings: Settings | None = None,
    out_dir: str | Path | None = None,
    progress: bool | Progress = True,
    model: Model | None = None,
) -> Design:
    """Optimise a design from ``x0`` (shape ``(m, nel)`` or ``(m, *grid.shape)``).

    Bad settings or a bad initial design fail with :class:`FemError` before any solve.
    With ``out_dir`` (created if missing), checkpoints of the own MMA go to ``out_dir/checkpoint.npz``
    and a matching checkpoint there is resumed; a finished run is not iterated again. An NLopt run
    writes no checkpoint and starts over.
    """
    settings = settings or Settings()
    model = model or Model(scene)
    x0 = model.check_design(x0, "initial design")
    loop = _Loop(scene, x0, settings, model)
    fingerprint = run_fingerprint(scene, settings, x0)
    ckpt = None
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        if settings.optimizer == "mma":
            ckpt = Path(out_dir) / "checkpoint.npz"
    resumed = ckpt is not None and ckpt.is_file() and loop.load(ckpt, fingerprint)
    already_finished = resumed and loop.finished is not None
    t_start = time.perf_counter()
    if not resumed:
        try:
            _start_cost(loop)
        except _AnalysisFailedError as exc:
            return Design(x=x0, evaluation=exc.evaluation, status="failed", reason=exc.reason, iterations=0,
                          seconds=time.perf_counter() - t_start, cost=loop.cost, cost_value=float("nan"),
                          initial_cost=float("nan"))
    bar = progress if isinstance(progress, Progress) else Progress(settings.max_iter, enabled=bool(progress))
    try:
        if loop.finished is None:
            x, status, reason, analysed = _Run(loop, bar, ckpt, fingerprint, t_start).iterate()
        else:
            (status, reason), x, analysed = loop.finished, loop.x, None
        design = _finish(loop, x, status, reason, loop.iteration, None if already_finished else bar,
                         loop.seconds_before + time.perf_counter() - t_start, analysed)
    finally:
        if not isinstance(progress, Progress):
            bar.close()
    return replace(design, already_finished=already_finished)


def _finish(loop: _Loop, x: np.ndarray, status: str, reason: str, iterations: int, bar: Progress | None,
            seconds: float, analysed: tuple[Evaluation, float] | None = None) -> Design:
    """The one final step of every optimiser: analyse ``x`` (unless ``analysed`` holds it) and decide its status.

    A run ends ``failed`` (whatever its optimiser said) when the cost of ``x`` cannot be computed (an
    overflowing penalty: reported, not raised), when ``x`` is no better than the start, or when the final
    analysis misses its tolerance. ``bar`` (None: a finished run resumed, nothing new to show) gets the final
    line: the iteration lines show the design each step started from, this is the design the steps ended with.
    """
    if analysed is not None:
        ev, value = analysed
    else:
        try:
            ev, value, _ = loop.evaluate(x)
        except FemError as exc:
            ev, value = loop.model.evaluate(x, gradients=()), float("nan")
            status, reason = "failed", (reason if status == "failed" else f"final cost: {exc}")
    if bar is not None:
        bar.final(iterations, cost=value, SE=ev.strain_energy_mJ, D=ev.output_displacement_mm, EL=ev.energy_loss)
    if status != "failed" and not value < loop.initial_cost:
        status, reason = "failed", (f"no better than its start: cost {value:.6g} vs initial "
                                    f"{loop.initial_cost:.6g} ({reason})")
    if status != "failed" and not ev.converged:
        status, reason = "failed", f"final analysis: {ev.reason}"
    return Design(x=x, evaluation=ev, status=status, reason=reason, iterations=iterations, seconds=seconds,
                  cost=loop.cost, cost_value=value, initial_cost=loop.initial_cost, history=loop.history)


class _HaltError(Exception):
    """Ends a run inside the optimiser's ``evaluate``, at the design it was asked to analyse (``_Loop.x``).

    ``reason`` says why an analysis failed; None means the run had already stopped and the design it stopped
    at cannot be analysed, which :func:`_finish`, analysing it again, reports.
    """

    def __init__(self, reason: str | None) -> None:
        super().__init__(reason)
        self.reason = reason


class _Run:
    """The bookkeeping of one session of iterations, the same for every optimiser.

    The optimiser drives the run (:meth:`fem.optim.interface.Optimizer.minimize`); :meth:`evaluate` is
    the problem it sees and :meth:`callback` stops it. Every analysis it asks for is checked: a failed
    solve, a cost that cannot be computed or a value that is not finite ends the run ``failed`` (raised
    as :class:`_HaltError` through the optimiser, never past :meth:`iterate`). When it asks for the next
    design, the iteration of the design analysed before is complete: it gets its history row (its
    ``change`` is the distance to the design asked for), its progress line, the stopping rules and the
    iteration cap, and a checkpoint every ``checkpoint_every`` iterations and when a rule fires (taken
    before the next analysis, so that a resumed run repeats it exactly). Once a rule has fired, the
    design asked for is analysed once more, as the final design of the own MMA (its last iterate), and
    the callback stops the optimiser. For the own MMA the analyses come in the order of the plain loop
    "analyse, step, record, check", so that a run and its resumed copy repeat each other bit for bit.
    """

    def __init__(self, loop: _Loop, bar: Progress, ckpt: Path | None, fingerprint: str, t_start: float) -> None:
        self.loop, self.bar, self.ckpt, self.fingerprint, self.t_start = loop, bar, ckpt, fingerprint, t_start
        self.own_mma = loop.settings.optimizer == "mma"
        self.stop: tuple[str, str] | None = None
        #: the design analysed last, its analysis, cost, constraint values and the time its iteration began
        self.previous: tuple[np.ndarray, Evaluation, float, np.ndarray, float] | None = None

    def optimizer(self) -> Optimizer:
        """The optimiser of the settings: the loop's MMA (its state is checkpointed) or NLopt's CCSA."""
        loop, s = self.loop, self.loop.settings
        if self.own_mma:
            return loop.mma
        from fem.optim.nlopt_mma import NloptCCSA  # NLopt is imported only when used

        return NloptCCSA(loop.x.size, loop.m, 0.0, 1.0, algorithm=s.optimizer.removeprefix("nlopt_"),
                         xtol=1e-2 * s.change_tol, ftol_rel=1e-6, inner_maxeval=s.inner_maxeval,
                         dual_ftol_rel=s.dual_ftol_rel)

    def iterate(self) -> tuple[np.ndarray, str, str, tuple[Evaluation, float] | None]:
        """Run the optimiser to the end; the design it ends with, status, reason and the design's analysis if done."""
        loop, s = self.loop, self.loop.settings
        if loop.iteration >= s.max_iter:  # a checkpoint written at the cap before its run could record it
            self.stop = ("max_iter", f"reached the iteration cap of {s.max_iter}")
            self._save(self.stop)
            return loop.x, *self.stop, None
        try:
            result = self.optimizer().minimize(self.evaluate, loop.x.ravel(), max_iter=s.max_iter - loop.iteration,
                                               callback=self.callback)
        except _HaltError as exc:
            if exc.reason is None:
                return loop.x, *self.stop, None
            self._save(("failed", exc.reason))
            return loop.x, "failed", exc.reason, None
        if self.stop is None:  # the optimiser ended by its own rule (NLopt's tolerances, or its failure)
            self.stop = (result.status if result.status in STATUSES else "failed", result.reason)
            self._save(self.stop)
        x = result.x.reshape(loop.x.shape)
        last = self.previous
        analysed = (last[1], last[2]) if last is not None and last[0].tobytes() == x.tobytes() else None
        return x, *self.stop, analysed

    def evaluate(self, xf: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """The optimiser's problem at ``xf``: close the last iteration, analyse, check, scale."""
        loop = self.loop
        loop.x = x = np.array(xf, dtype=float).reshape(loop.x.shape)
        if self.previous is not None and self.stop is None:
            self.stop = self._record(x)
        t = time.perf_counter()
        where = f"iteration {loop.iteration}"
        try:
            ev, value, grad = loop.evaluate(x)
        except FemError as exc:  # e.g. an exponential penalty that overflows
            raise _HaltError(None if self.stop else f"{where}: {exc}") from None
        finite = bool(np.isfinite(value) and np.all(np.isfinite(grad)))
        if self.stop is None and not ev.converged:
            raise _HaltError(f"{where}: {ev.reason}")
        if not finite:
            raise _HaltError(None if self.stop else f"{where}: the cost or its gradient is not finite")
        fval, dfdx = loop.constraints(ev)
        self.previous = (x, ev, value, fval, t)
        # the own MMA keeps the cost O(1) against the volume; NLopt compares costs across evaluations
        scale = min(loop.scale, 1.0 / max(abs(value), 1e-300)) if self.own_mma else loop.scale
        return value * scale, grad.ravel() * scale, fval, dfdx

    def callback(self, iteration: int, x: np.ndarray, f0: float, fval: np.ndarray) -> bool:
        """Stop the optimiser once a stopping rule has fired (the optimiser's iteration count is not used)."""
        return self.stop is not None

    def _record(self, x_next: np.ndarray) -> tuple[str, str] | None:
        """The iteration of the design analysed last is done: history row, progress, stopping rules, checkpoint."""
        loop, s = self.loop, self.loop.settings
        x, ev, value, fval, t = self.previous
        step = np.abs(x_next - x)
        change = float(step.max())
        loop.history.append({
            "iteration": loop.iteration, "cost": value, "SE": ev.strain_energy_mJ, "D": ev.output_displacement_mm,
            "EL": ev.energy_loss, "change": change, "mean_change": float(step.mean()),
            "SE_struct": ev.structural_strain_energy_mJ,
            **{f"vol{k + 1}": float(v) for k, v in enumerate(ev.volume_fractions)},
            "max_constraint": float(fval.max()), "seconds": time.perf_counter() - t,
        })
        loop.iteration += 1
        self.bar.update(loop.iteration, cost=value, SE=ev.strain_energy_mJ, D=ev.output_displacement_mm,
                        EL=ev.energy_loss, change=change)
        stop = _stopping_rule(loop.history, s, loop.initial_cost, 1.0 / loop.scale, change_rule=self.own_mma)
        if stop is None and loop.iteration >= s.max_iter:
            stop = ("max_iter", f"reached the iteration cap of {s.max_iter}")
        if stop is not None or loop.iteration % s.checkpoint_every == 0:
            self._save(stop)
        return stop

    def _save(self, finished: tuple[str, str] | None) -> None:
        if self.ckpt is not None:
            self.loop.save(self.ckpt, self.fingerprint,
                           self.loop.seconds_before + time.perf_counter() - self.t_start, finished)


def _stopping_rule(history: list[dict], s: Settings, initial_cost: float, magnitude: float, *,
                   change_rule: bool = True) -> tuple[str, str] | None:
    """The first rule that fires after the last iteration, or None (``magnitude``: the cost's initial size).

    ``change_rule=False`` leaves out the design-change rule (NLopt applies its own, on its steps).
    """
    last = history[-1]
    mean_change = last.get("mean_change", last["change"])  # rows of checkpoints older than the mean: the max
    if change_rule and last["max_constraint"] <= 1e-3:
        if last["change"] < s.change_tol:
            return "converged", f"design change {last['change']:.2e} below {s.change_tol:g}"
        if mean_change < s.mean_change_tol:
            return "converged", f"mean design change {mean_change:.2e} below {s.mean_change_tol:g}"
    costs = np.array([h["cost"] for h in history])
    if len(costs) >= s.cost_window and last["max_constraint"] <= 1e-3:
        window = costs[-s.cost_window:]
        spread = np.abs(window - window[-1]).max()
        if spread <= s.cost_tol * abs(window[-1]):
            return "converged", (f"the cost settled: the last {s.cost_window} costs lie within "
                                 f"{spread / abs(window[-1]):.1e} of the last (mean design change {mean_change:.2e})")
    if len(costs) > s.diverge_window:
        tail = costs[-(s.diverge_window + 1):]
        if np.all(np.diff(tail) > 0) and tail[-1] > initial_cost:
            return "diverged", f"the cost rose for {s.diverge_window} iterations and exceeds its initial value"
    if len(costs) > s.stall_window:
        best_before = costs[: -s.stall_window].min()
        best_now = costs.min()
        if best_before - best_now < s.stall_rel * max(abs(best_before), magnitude):
            return "stalled", (f"the best cost improved by less than {s.stall_rel:g} (relative) "
                               f"in {s.stall_window} iterations")
    return None

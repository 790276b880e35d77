"""Shape refinement by differentiable rendering: Adam or L-BFGS over the vertices (report section 3.2).

``refine(obs, template, init_vertices, settings)`` starts from any initial shape (the template
placed by rigid ICP for the ``optimize`` method, DeformNet's prediction for ``hybrid``), renders it
with the splat renderer and minimises the weighted sum of the terms of :mod:`sft.refine.losses`,
with early stopping on a loss plateau and an iteration cap.

Two optimisers (``RefineSettings.optimizer``): Adam, the report's, one render per step; and
L-BFGS (``torch.optim.LBFGS`` with a strong-Wolfe line search), whose curvature estimate handles
the stiff terms (edge lengths, normals) that hold Adam's steps small, so that it gets as far in
a fraction of the renders. L-BFGS runs in phases of ``lbfgs_phase`` iterations within which the
objective is held fixed (its landmark scale, fades and flow correspondences change between phases
only), since the line search compares values of one function. With ``precondition`` > 0 it runs in
a smoothing metric: over ``z`` with the vertices ``x0 + M z``, ``M M^T = (I + c L)^-1``
(:func:`smoothing_basis`), which is L-BFGS whose initial inverse Hessian is that smoothing operator.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

import torch

from sft.errors import InputError
from sft.observation import Observation
from sft.refine.losses import (COLOUR_TERMS, DEFAULT_WEIGHTS, PAPER_WEIGHTS, TERMS, WIDE_WEIGHTS, LossWeights,
                               RobustSettings, TermInputs, evaluate_terms)
from sft.render.raycast import template_texture
from sft.render.splat import SplatSettings, face_samples, sample_albedo, splat
from sft.settings import (Settings, check_bool, check_choice, check_device, check_int, check_positive, check_range,
                          resolve_device)
from sft.template import Template

__all__ = ["OPTIMIZERS", "RefineResult", "RefineSettings", "RefineStep", "WEIGHT_PRESETS", "refine", "refine_batch", "refine_steps",
           "resolve_weights", "smoothing_basis"]

OPTIMIZERS = ("adam", "lbfgs")

WEIGHT_PRESETS = {"default": DEFAULT_WEIGHTS, "paper": PAPER_WEIGHTS, "wide": WIDE_WEIGHTS}
_SCHEDULE = {t.name: t.schedule for t in TERMS}


def resolve_weights(weights: LossWeights | str) -> LossWeights:
    """``weights`` itself, or the preset it names ({'default', 'paper', 'wide'}).

    Raises:
        InputError: an unknown preset name.
    """
    if isinstance(weights, str):
        if weights not in WEIGHT_PRESETS:
            raise InputError(f"weights must be a LossWeights or one of {sorted(WEIGHT_PRESETS)}, got {weights!r}")
        return WEIGHT_PRESETS[weights]
    if not isinstance(weights, LossWeights):
        raise InputError(f"weights must be a LossWeights or one of {sorted(WEIGHT_PRESETS)}, got {weights!r}")
    return weights


@dataclass(frozen=True)
class RefineSettings(Settings):
    """Settings of :func:`refine`.

    Attributes:
        weights: a :class:`~sft.refine.losses.LossWeights` or a preset name {'default', 'paper', 'wide'}.
        optimizer: ``'adam'`` (one render per iteration) or ``'lbfgs'`` (see the module notes).
        iterations: cap on the optimiser's iterations.
        lr: Adam step (None: 0.005 of the template's shorter side), cosine-decayed to a tenth.
            L-BFGS takes the step its line search finds and ignores it.
        lbfgs_phase: L-BFGS iterations per phase (the objective's schedule is held within one).
        lbfgs_evaluations: L-BFGS's cap on objective evaluations (renders) per iteration, the line
            search's included, pooled over a phase (checked between iterations: a line search under
            way finishes).
        patience, min_improvement: stop when the best loss has not improved by ``min_improvement``
            (relative) for ``patience`` iterations, counted once the objective stops changing (the
            landmark scale has fallen and the faded terms are gone): before that a rise is the
            objective's, not the fit's. (L-BFGS checks at the start of each phase.)
        splat: the splat renderer's settings.
        max_points: observed points kept for the Chamfer term (a fixed, seeded subset): the
            nearest-neighbour search dominates an iteration's cost otherwise.
        coarse_fraction: share of the iterations run at half the image resolution first (0: none).
        landmark_sigma: the landmark term's robust scale (in shorter sides) at the first iteration
            and from ``landmark_anneal`` of the cap on, lowered geometrically in between (graduated
            non-convexity: far-off starts feel every match, the end trusts only those that agree).
        landmark_anneal: the share of the cap over which the landmark scale falls, in (0, 1].
        rgb_sigma: window (Gaussian sigma, pixels) of the ``rgb_coarse`` term's colour averages.
        flow_every: recompute the ``flow`` term's correspondences (:func:`sft.refine.flow.flow_matches`,
            from the current estimate's render) every this many iterations; 0: no flow term.
        flow_sigma: the flow term's Geman-McClure scale, in shorter sides.
        wide_until: the weights of the terms with a ``'fade'`` schedule (``rgb_coarse``, ``flow``)
            fall linearly to 0 at this share of the cap (1: never): they widen the basin, and the
            end is the other terms' fit.
        robust: robust penalties on the pixel and Chamfer terms (:class:`~sft.refine.losses.RobustSettings`;
            kind ``'none'``: squared residuals).
        neutral_holes: depth holes (mask pixels without valid depth) neither pull nor push: the
            surface points that project into one leave the Chamfer term's surface-to-observation
            direction (they would otherwise be drawn to the nearest observed point across the hole).
        edge_band: the pixel terms' weight rises from a quarter at the observed mask's edge to 1 at
            this many pixels inside it (the segmentation's least certain pixels, where a camera's
            depth mixes cloth and table); 0: every pixel weighs 1.
        precondition: L-BFGS only: the weight ``c`` of a smoothing metric. The optimiser then works
            on ``z`` with the vertices ``x = x0 + M z``, ``M M^T = (I + c L)^-1`` (``L`` the
            template's graph Laplacian, :func:`smoothing_basis`), so that its steps move
            neighbouring vertices together and its curvature pairs need fewer iterations to reach
            the stiff edge terms' scale; 0: the vertices themselves.
        device: where the refinement runs (``'cpu'``, ``'cuda'``, ``'cuda:1'``): the renders, the
            terms, the Chamfer search and the optimiser. The observation and template stay where
            they are and are copied there once; only the optical flow (OpenCV, every
            ``flow_every`` iterations) goes through the host. The result is on the CPU.
    """

    weights: str | LossWeights = "default"
    optimizer: str = "adam"
    iterations: int = 300
    lr: float | None = None
    lbfgs_phase: int = 5
    lbfgs_evaluations: int = 2
    patience: int = 30
    min_improvement: float = 1e-4
    splat: SplatSettings = SplatSettings()
    max_points: int = 1500
    coarse_fraction: float = 0.0
    landmark_sigma: tuple[float, float] = (0.25, 0.025)
    landmark_anneal: float = 0.3
    rgb_sigma: float = 4.0
    flow_every: int = 0
    flow_sigma: float = 0.1
    wide_until: float = 1.0
    robust: RobustSettings = RobustSettings()
    neutral_holes: bool = False
    edge_band: float = 0.0
    precondition: float = 0.0
    device: str = "cpu"

    def _check(self) -> None:
        resolve_weights(self.weights)
        check_choice("refine.optimizer", self.optimizer, OPTIMIZERS)
        check_int("refine.iterations", self.iterations, minimum=1)
        check_int("refine.lbfgs_phase", self.lbfgs_phase, minimum=1)
        check_int("refine.lbfgs_evaluations", self.lbfgs_evaluations, minimum=1)
        if self.lr is not None:
            check_positive("refine.lr", self.lr)
        check_int("refine.patience", self.patience, minimum=1)
        check_positive("refine.min_improvement", self.min_improvement, allow_zero=True)
        check_int("refine.max_points", self.max_points, minimum=1)
        check_range("refine.coarse_fraction", self.coarse_fraction, 0.0, 1.0)
        sigma = self.landmark_sigma
        if not (isinstance(sigma, (tuple, list)) and len(sigma) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in sigma)):
            raise InputError(f"refine.landmark_sigma must be two positive scales (first, last), got {sigma!r}")
        check_range("refine.landmark_anneal", self.landmark_anneal, 0.0, 1.0, lo_open=True)
        check_positive("refine.rgb_sigma", self.rgb_sigma)
        check_int("refine.flow_every", self.flow_every, minimum=0)
        check_positive("refine.flow_sigma", self.flow_sigma)
        check_range("refine.wide_until", self.wide_until, 0.0, 1.0, lo_open=True)
        if not isinstance(self.robust, RobustSettings):
            raise InputError(f"refine.robust must be a RobustSettings, got {type(self.robust).__name__}")
        check_bool("refine.neutral_holes", self.neutral_holes)
        check_positive("refine.edge_band", self.edge_band, allow_zero=True)
        check_positive("refine.precondition", self.precondition, allow_zero=True)
        if self.precondition > 0 and self.optimizer != "lbfgs":
            raise InputError(f"refine.precondition ({self.precondition:g}) sets L-BFGS's metric; it needs "
                             f"refine.optimizer='lbfgs', got {self.optimizer!r} (set refine.precondition=0 for Adam)")
        check_device("refine.device", self.device)

    @property
    def loss_weights(self) -> LossWeights:
        return resolve_weights(self.weights)


@dataclass
class RefineResult:
    """Attributes: ``vertices`` (V, 3), ``history`` (total and each term: per Adam iteration; at
    the start of each L-BFGS phase and at its end), ``iterations`` run, ``evaluations`` (renders
    with gradients), whether it ``converged`` (plateau) before the cap, ``used_depth``
    (False when the observation had no valid depth: RGB and silhouette terms only) and
    ``used_colour`` (False for a depth-only observation: the :data:`~sft.refine.losses.COLOUR_TERMS`
    and the landmarks were off)."""

    vertices: torch.Tensor
    history: list[dict] = field(default_factory=list)
    iterations: int = 0
    evaluations: int = 0
    converged: bool = False
    used_depth: bool = True
    used_colour: bool = True


@dataclass
class _Problem:
    """What stays fixed over one refinement: images per resolution level, observed points,
    landmarks, the weights in force and the step from which the objective no longer changes."""

    levels: dict
    observed: torch.Tensor | None
    landmarks: tuple | None
    weights: dict
    has_depth: bool
    off: tuple[str, ...]
    switch: int
    anneal_steps: float
    fixed_from: int
    holes: torch.Tensor | None = None

    def to(self, device: torch.device) -> "_Problem":
        """The same problem with its tensors (and the levels' cameras) on ``device``."""
        move = lambda x: None if x is None else x.to(device)  # noqa: E731
        levels = {f: (camera.to(device=device), {k: v.to(device) for k, v in images.items()})
                  for f, (camera, images) in self.levels.items()}
        landmarks = None if self.landmarks is None else tuple(x.to(device) for x in self.landmarks)
        return replace(self, levels=levels, observed=move(self.observed), landmarks=landmarks, holes=move(self.holes))


def _check_inputs(obs: Observation, template: Template, init_vertices) -> torch.Tensor:
    init = torch.as_tensor(init_vertices, dtype=torch.float32)
    if init.shape != template.verts.shape:
        raise InputError(f"init_vertices must have shape {tuple(template.verts.shape)}, got {tuple(init.shape)}")
    if not obs.mask.any():
        raise InputError("the observation's mask is empty: there is nothing to refine against")
    return init


def _prepare(obs: Observation, template: Template, settings: RefineSettings, matches) -> _Problem:
    from sft.pointcloud import observed_points

    s = settings
    levels = {1: (obs.camera, _images(obs, 1))}
    if s.coarse_fraction > 0 and min(obs.height, obs.width) >= 32:
        levels[2] = (_scaled_camera(obs.camera, 2), _images(obs, 2))
    if s.edge_band > 0:
        for f, (_, images) in levels.items():
            images["edge_weight"] = _edge_weight(images["mask"], s.edge_band / f)
    pts = observed_points(obs, normals=False).points
    has_depth = len(pts) > 0
    w = s.loss_weights.to_dict()
    if not has_depth:  # no depth: RGB and silhouette terms only, and say so in the history
        w.update(depth=0.0, chamfer=0.0, normals=0.0, silhouette=max(w["silhouette"], 1.0))
    # No colour (a depth-only observation): the colour terms are off and not computed, and
    # landmarks found in colour (texture matches) are left out; correspondences made without
    # colour (a dense network's) stay. Terms that are never computed read 0 in the history.
    off = () if obs.has_rgb else COLOUR_TERMS
    if off:
        w.update({k: 0.0 for k in off})
        if matches is None or matches.from_colour:
            w.update(landmarks=0.0)
    if len(pts) > s.max_points:
        keep = torch.randperm(len(pts), generator=torch.Generator().manual_seed(0))[: s.max_points]
        pts = pts[keep]
    landmarks = _as_landmarks(matches, template) if matches is not None and w["landmarks"] > 0 else None
    anneal_steps = max(1.0, s.landmark_anneal * (s.iterations - 1))
    switch = int(s.coarse_fraction * s.iterations)
    sigma0, sigma1 = s.landmark_sigma
    # The step from which the objective is fixed: losses before it are not compared.
    fading = s.wide_until < 1.0 and any(
        _SCHEDULE[k] == "fade" and w[k] > 0 and (k != "flow" or s.flow_every > 0) for k in w)
    annealed = s.robust.kind == "geman-mcclure" and s.robust.anneal > 1.0
    fixed_from = max(switch if 2 in levels else 0,
                     int(anneal_steps) if (landmarks is not None and sigma0 != sigma1) or annealed else 0,
                     int(s.wide_until * s.iterations) if fading else 0)
    holes = None
    if s.neutral_holes and has_depth:
        hole = obs.mask[0] & ~(obs.depth[0] > 0)
        holes = hole if hole.any() else None
    return _Problem(levels, pts[None] if has_depth else None, landmarks, w, has_depth, off, switch, anneal_steps, fixed_from,
                    holes)


def smoothing_basis(template: Template, weight: float, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """(V, V) the matrix ``M = C^-T`` of the Cholesky factor ``C C^T = I + weight L``, ``L`` the
    template's uniform graph Laplacian (degree minus adjacency over its edges): ``M M^T = (I + weight
    L)^-1``. Gradient steps in ``z`` with ``x = x0 + M z`` are steps in ``x`` smoothed by that inverse.
    Factored once per topology and weight (a few recent ones are kept), a new tensor each call.

    Raises:
        ValueError: ``weight`` <= 0.
    """
    if not weight > 0:
        raise ValueError(f"weight must be > 0, got {weight}")
    edges = template.edges.long().contiguous()
    basis = _smoothing_basis(template.num_verts, edges.numpy().tobytes(), float(weight))
    return basis.to(device=device, dtype=dtype, copy=True)


@functools.lru_cache(maxsize=8)
def _smoothing_basis(v: int, edge_bytes: bytes, weight: float) -> torch.Tensor:
    """:func:`smoothing_basis` in float64 on the CPU, for ``v`` vertices and the (E, 2) int64 edges' bytes."""
    edges = torch.frombuffer(bytearray(edge_bytes), dtype=torch.int64).reshape(-1, 2)
    lap = torch.zeros(v, v, dtype=torch.float64)
    lap[edges[:, 0], edges[:, 1]] = -1.0
    lap[edges[:, 1], edges[:, 0]] = -1.0
    lap.diagonal().copy_(-lap.sum(1))
    chol = torch.linalg.cholesky(torch.eye(v, dtype=torch.float64) + weight * lap)
    return torch.linalg.solve_triangular(chol.T, torch.eye(v, dtype=torch.float64), upper=True)


class _Plateau:
    """Keeps the best iterate once the objective is fixed, and says when to stop."""

    def __init__(self, init: torch.Tensor, fixed_from: int, patience: int, min_improvement: float):
        self.best, self.best_verts, self.since = float("inf"), init.clone(), 0
        self.fixed_from, self.patience, self.min_improvement = fixed_from, patience, min_improvement

    def update(self, it: int, value: float, verts: torch.Tensor, iterations: int = 1) -> bool:
        """``value`` at ``verts`` (1, V, 3), ``iterations`` since the last update."""
        if it < self.fixed_from:
            # No plateau stop (nor a best to keep) while the objective changes or before the fine level.
            self.best, self.best_verts, self.since = float("inf"), verts.detach()[0].clone(), 0
        elif value < self.best * (1.0 - self.min_improvement):
            self.best, self.best_verts, self.since = value, verts.detach()[0].clone(), 0
        else:
            self.since += iterations
        return self.since >= self.patience


def refine(
    obs: Observation,
    template: Template,
    init_vertices: torch.Tensor,
    settings: RefineSettings | None = None,
    *,
    matches=None,
    prior: torch.Tensor | None = None,
    progress: bool = False,
) -> RefineResult:
    """Refine ``init_vertices`` (V, 3) to explain ``obs``.

    Args:
        settings: :class:`RefineSettings` (its defaults when None).
        matches: texture matches (:class:`sft.geometry.correspondences.Matches`) for the
            ``landmarks`` term; those without depth are left out. None: no landmark term.
            A depth-only observation (``obs.has_rgb`` False) runs without the colour terms
            (:data:`~sft.refine.losses.COLOUR_TERMS`: weights 0, never computed) and without
            landmarks found in colour (``matches.from_colour``; a dense network's stay).
        prior: (V, 3) the shape the ``temporal`` term ties the estimate to (a tracker's
            prediction for this frame); None: no temporal term.
        progress: show a progress bar.

    Raises:
        InputError: ``init_vertices`` of another shape than the template's, or an empty mask.
    """
    s = _check_settings(settings)
    init = _check_inputs(obs, template, init_vertices)
    return _refine_runs(obs, template, init[None], s, matches, prior, progress)[0]


def refine_batch(
    obs: Observation,
    template: Template,
    init_vertices,
    settings: RefineSettings | None = None,
    *,
    matches=None,
    prior: torch.Tensor | None = None,
) -> list[RefineResult]:
    """Refine several starts of one observation at once: the result of :func:`refine` on each,
    with every objective evaluation rendering the starts still running as one batch.

    Each start keeps its own optimiser state: its own Adam moments, or its own L-BFGS history and
    line search (the starts' line searches run in lockstep, each its own step length, and a start
    whose search has ended waits for the others), and its own plateau stop. With one torch thread
    the results match :func:`refine`'s; with more, a batched render sums in another order, and the
    last digits it changes can grow along an L-BFGS path.

    Args:
        init_vertices: (B, V, 3) the starts, or a sequence of B (V, 3) ones.
        settings, matches, prior: as in :func:`refine`, the same for every start.

    Returns:
        B :class:`RefineResult`, in the order of the starts.

    Raises:
        InputError: no start, a start of another shape than the template's, or an empty mask.
    """
    s = _check_settings(settings)
    if isinstance(init_vertices, torch.Tensor) and init_vertices.ndim != 3:
        raise InputError(f"init_vertices must have shape (B, V, 3) or be a sequence of (V, 3) starts, "
                         f"got shape {tuple(init_vertices.shape)}")
    if len(init_vertices) == 0:
        raise InputError("refine_batch needs at least one start, got none")
    inits = torch.stack([_check_inputs(obs, template, v) for v in init_vertices])
    return _refine_runs(obs, template, inits, s, matches, prior, False)


@dataclass(frozen=True)
class RefineStep:
    """One step of :func:`refine_steps`.

    Attributes:
        vertices: (V, 3) the estimate so far: the start while the objective's schedule still
            changes (a coarse level, fading terms, annealed landmarks: an iterate then may explain
            the observation worse than the start), then the best iterate of the fixed objective;
            on the last step the result's.
        iterations: iterations run so far.
        evaluations: objective evaluations (renders with gradients) so far.
        result: the :class:`RefineResult` on the last step (the same as :func:`refine`'s), else None.
    """

    vertices: torch.Tensor
    iterations: int
    evaluations: int
    result: RefineResult | None = None


def refine_steps(
    obs: Observation,
    template: Template,
    init_vertices: torch.Tensor,
    settings: RefineSettings | None = None,
    *,
    matches=None,
    prior: torch.Tensor | None = None,
) -> Iterator[RefineStep]:
    """:func:`refine`, one step at a time: a generator of :class:`RefineStep`, one after each
    L-BFGS phase (``lbfgs_phase`` iterations) or Adam iteration; the last, after the optimiser's
    last step, carries the result.

    The steps are :func:`refine`'s own (the same vertices in the end): a caller with a budget per
    call (a tracker's frame) runs a few, uses the estimate so far and goes on later; closing the
    generator abandons the refinement. The arguments are :func:`refine`'s.

    Raises:
        InputError: as :func:`refine`, when the generator is created.
    """
    s = _check_settings(settings)
    init = _check_inputs(obs, template, init_vertices)
    return _steps_of_one(_refine_steps(obs, template, init[None], s, matches, prior, False), init, s.iterations)


def _steps_of_one(steps, init: torch.Tensor, iterations: int) -> Iterator[RefineStep]:
    """The :class:`RefineStep` of one run's ``_refine_steps`` from ``init`` (V, 3); the optimiser's
    last step and the result (its value where the last phase ended) come as one."""
    try:
        while True:
            try:
                runs = next(steps)
            except StopIteration as stop:
                result = stop.value[0]
                yield RefineStep(result.vertices, result.iterations, result.evaluations, result)
                return
            run = runs[0]
            if run.done is None and run.reached < iterations:
                fixed = run.plateau.best < float("inf")  # the plateau keeps a best once the objective is fixed
                yield RefineStep((run.plateau.best_verts.cpu() if fixed else init).clone(), run.reached, run.evaluations)
    finally:
        steps.close()  # abandoned early: the refinement's own generator ends too


def _check_settings(settings) -> RefineSettings:
    s = RefineSettings() if settings is None else settings
    if not isinstance(s, RefineSettings):
        raise InputError(f"settings must be a RefineSettings, got {type(s).__name__}")
    return s


@dataclass(eq=False)
class _Run:
    """One start's optimisation: its parameter (the vertices, or ``z`` of the smoothing metric
    with the vertices ``origin + M z``), optimiser, plateau and history."""

    param: torch.Tensor
    origin: torch.Tensor | None
    plateau: _Plateau
    opt: object = None
    sched: object = None
    history: list = field(default_factory=list)
    record: list = field(default_factory=list)
    flow: tuple | None = None
    flow_round: int = -1
    evaluations: int = 0
    reached: int = 0  # the iterations run so far
    done: int | None = None
    converged: bool = False

    def vertices(self, basis_t: torch.Tensor | None) -> torch.Tensor:
        """(1, V, 3) the current vertices."""
        if basis_t is None:
            return self.param
        # M z as (z^T M^T)^T: a (3, V) x (V, V) product is several times faster than (V, V) x (V, 3)
        return self.origin + (self.param[0].t() @ basis_t).t()[None]


def _refine_runs(obs: Observation, template: Template, inits: torch.Tensor, s: RefineSettings, matches, prior,
                 progress: bool) -> list[RefineResult]:
    """:func:`refine` of each of the (B, V, 3) checked starts ``inits``, evaluated together."""
    steps = _refine_steps(obs, template, inits, s, matches, prior, progress)
    while True:
        try:
            next(steps)
        except StopIteration as stop:
            return stop.value


def _refine_steps(obs: Observation, template: Template, inits: torch.Tensor, s: RefineSettings, matches, prior,
                  progress: bool):
    """:func:`_refine_runs` as a generator: it yields the runs after each step (an L-BFGS phase or
    an Adam iteration) and returns the results."""
    from tqdm import tqdm

    from sft.refine.flow import flow_matches

    device = resolve_device("refine.device", s.device)
    problem = _prepare(obs, template, s, matches).to(device)
    w = problem.weights
    scale = template.shorter_side
    lr = 0.005 * scale if s.lr is None else s.lr
    sigma0, sigma1 = s.landmark_sigma
    bary = face_samples(1, device=device)  # one surface point per face (its centroid) for the Chamfer term
    faces, uvs = template.faces.to(device), template.uvs.to(device)
    # The samples' texture colours are fixed: looked up once, not at every render.
    albedo = sample_albedo(faces, uvs, template_texture(template, device=device), s.splat.subdivision)
    edges, rest = template.edges.to(device), template.rest_edge_lengths.to(device)
    # L-BFGS over z with verts = init + M z, M M^T = (I + c L)^-1: its metric is the smoothing one.
    basis_t = smoothing_basis(template, s.precondition, device=device).t().contiguous() if s.precondition > 0 else None
    runs = []
    for init in inits:
        if basis_t is None:
            param, origin = init.clone().to(device)[None].requires_grad_(), None
        else:
            origin = init.clone().to(device)[None]
            param = torch.zeros_like(origin).requires_grad_()
        runs.append(_Run(param, origin, _Plateau(init, problem.fixed_from, s.patience, s.min_improvement)))
    if prior is not None:
        prior = torch.as_tensor(prior, dtype=torch.float32)
        if prior.shape != inits.shape[1:]:
            raise InputError(f"prior must have shape {tuple(inits.shape[1:])}, got {tuple(prior.shape)}")
        prior = prior.to(device)[None]
    lbfgs = s.optimizer == "lbfgs"
    stride = s.lbfgs_phase if lbfgs else 1

    def new_optimizer(param):
        if lbfgs:
            return torch.optim.LBFGS([param], lr=1.0, max_iter=s.lbfgs_phase, history_size=20,
                                     max_eval=s.lbfgs_evaluations * s.lbfgs_phase, line_search_fn="strong_wolfe")
        return torch.optim.Adam([param], lr=lr)

    def fade_at(it: int) -> float:
        # The faded terms guide the first part only; the end is the other terms' fit (and once
        # faded out they are not computed).
        return max(0.0, 1.0 - it / max(1.0, s.wide_until * s.iterations)) if s.wide_until < 1.0 else 1.0

    def objective(batch: list[_Run], it: int) -> list[tuple[torch.Tensor, dict]]:
        """Each run's weighted total and terms at its current vertices under iteration ``it``'s
        schedule, from one render of them all."""
        # Coarse to fine: the first iterations at half resolution (wider basins, cheaper steps).
        camera, images = problem.levels[2] if 2 in problem.levels and it < problem.switch else problem.levels[1]
        verts = batch[0].vertices(basis_t) if len(batch) == 1 else torch.cat([r.vertices(basis_t) for r in batch])
        rendered = splat(verts, faces, camera, settings=s.splat, albedo=albedo)
        surfaces = torch.einsum("sk,bfkc->bfsc", bary, verts[:, faces]).reshape(len(batch), -1, 3)
        progress_share = min(1.0, it / problem.anneal_steps)
        fade = fade_at(it)
        factor = {k: fade if _SCHEDULE[k] == "fade" else 1.0 for k in w}
        weights = None if problem.holes is None else _off_holes(surfaces.detach(), problem.levels[1][0], problem.holes)
        inputs = TermInputs(verts, rendered, images, problem.observed, surfaces, faces, edges, rest, scale,
                            landmarks=problem.landmarks,
                            landmark_sigma=sigma0 * (sigma1 / sigma0) ** progress_share,
                            coarse_sigma=s.rgb_sigma, flow=batch[0].flow if len(batch) == 1 else [r.flow for r in batch],
                            flow_sigma=s.flow_sigma, robust=s.robust if s.robust.kind != "none" else None,
                            robust_factor=s.robust.anneal ** (1.0 - progress_share)
                            if s.robust.kind == "geman-mcclure" else 1.0,
                            surface_weights=weights, prior=prior)
        terms = evaluate_terms(inputs, {k: w[k] * factor[k] for k in w}, off=problem.off)  # each (B,)
        totals = sum(w[k] * factor[k] * v for k, v in terms.items())
        return [(totals[i], {k: v[i] for k, v in terms.items()}) for i in range(len(batch))]

    for run in runs:
        run.opt = new_optimizer(run.param)
        # Adam: cosine decay to a tenth of the step, large moves first, then settle into the details.
        run.sched = None if lbfgs else torch.optim.lr_scheduler.CosineAnnealingLR(
            run.opt, T_max=max(1, s.iterations), eta_min=0.1 * lr)
    bar = tqdm(range(s.iterations), disable=not progress, unit="it")
    for it in bar:
        live = [r for r in runs if r.done is None]
        if not live:
            break
        if it % stride:
            continue
        for run in live:
            if fade_at(it) == 0.0:
                run.flow = None
            elif s.flow_every > 0 and w["flow"] > 0 and it // s.flow_every != run.flow_round:
                run.flow_round = it // s.flow_every
                # OpenCV's flow runs on the host: the estimate's (V, 3) vertices go there, the matches come back.
                found = flow_matches(obs, template, run.vertices(basis_t).detach()[0].cpu())
                run.flow = tuple(x.to(device) for x in _as_landmarks(found, template))
        if lbfgs:
            heres = []
            for run in live:
                if 2 in problem.levels and problem.switch <= it < problem.switch + stride:
                    run.opt = new_optimizer(run.param)  # the fine level is another function: the curvature pairs no longer hold
                heres.append(run.vertices(basis_t).detach().clone())
                group = run.opt.param_groups[0]
                group["max_iter"] = min(stride, s.iterations - it)  # the last phase ends at the cap
                group["max_eval"] = s.lbfgs_evaluations * group["max_iter"]
                run.record = []
            _lbfgs_phases(live, lambda batch: objective(batch, it))
            steps = [(run.record[0][0], run.record[0][1], len(run.record)) for run in live]
        else:
            for run in live:
                run.opt.zero_grad()
            values = objective(live, it)
            sum(total for total, _ in values).backward()
            for run in live:
                run.opt.step()
                run.sched.step()
            heres = [run.vertices(basis_t) for run in live]
            steps = [(total, terms, 1) for total, terms in values]
        for run, here, (total, terms, n) in zip(live, heres, steps):
            run.evaluations += n
            run.reached = min(s.iterations, it + stride)
            entry = _history_entry(total, terms)  # one copy to the host per iteration
            run.history.append(entry)
            if run.plateau.update(it, entry["total"], here, stride):
                run.done, run.converged = it + 1, True
        bar.set_postfix(loss=f"{runs[0].history[-1]['total']:.4g}")
        yield runs
    ended = [r for r in runs if r.done is None]
    for run in ended:
        run.done = s.iterations
    if lbfgs and ended:  # the value where the last phase ended
        with torch.no_grad():
            values = objective(ended, s.iterations - 1)
        for run, (total, terms) in zip(ended, values):
            entry = _history_entry(total, terms)
            run.history.append(entry)
            run.plateau.update(s.iterations - 1, entry["total"], run.vertices(basis_t), 0)
    return [RefineResult(vertices=r.plateau.best_verts.cpu(), history=r.history, iterations=r.done,
                         evaluations=r.evaluations, converged=r.converged,
                         used_depth=problem.has_depth, used_colour=obs.has_rgb) for r in runs]


def _history_entry(total: torch.Tensor, terms: dict) -> dict[str, float]:
    """``{'total': ..., term: ...}`` as floats, fetched from the device in one copy."""
    values = torch.stack([total.detach().reshape(())] + [v.detach().reshape(()).to(total.dtype) for v in terms.values()])
    return dict(zip(["total", *terms], values.tolist()))


def _lbfgs_phases(runs: list[_Run], evaluate) -> None:
    """One ``opt.step`` of each run's L-BFGS over ``evaluate(runs) -> [(total, terms)]``; each
    run's ``record`` gets ``(total, terms)`` of every evaluation its step made, the first at the
    phase's start.

    One run steps here. Several step each in its own thread, in lockstep: a run's objective call
    waits until every run still stepping has made one, and all of them are evaluated as one batch
    (in this thread, where autograd records them). Each run's line search thus follows only its
    own values, as it would alone; a run whose step has ended drops out of the batches.
    """
    import threading

    def answer(batch: list[_Run]) -> list[torch.Tensor]:
        values = evaluate(batch)
        sum(total for total, _ in values).backward()
        for run, (total, terms) in zip(batch, values):
            run.record.append((total.detach(), {k: v.detach() for k, v in terms.items()}))
        return [total.detach() for total, _ in values]

    if len(runs) == 1:
        run = runs[0]

        def closure():
            run.opt.zero_grad()
            return answer([run])[0]

        run.opt.step(closure)
        return
    lock = threading.Condition()
    waiting: dict[int, None] = {}
    answers: dict[int, torch.Tensor | BaseException] = {}
    stepping = set(range(len(runs)))
    errors: list[BaseException] = []
    cancelled: list[BaseException] = []  # what stopped this thread while it waited (an interrupt)

    def step(i: int) -> None:
        def closure():
            runs[i].opt.zero_grad()
            with lock:
                waiting[i] = None
                lock.notify_all()
                lock.wait_for(lambda: i in answers or cancelled)
                value = answers.pop(i) if i in answers else cancelled[0]
            if isinstance(value, BaseException):
                raise value
            return value

        try:
            runs[i].opt.step(closure)
        except BaseException as error:  # handed to the caller below
            errors.append(error)
        finally:
            with lock:
                stepping.discard(i)
                lock.notify_all()

    threads = [threading.Thread(target=step, args=(i,), daemon=True) for i in range(len(runs))]
    for thread in threads:
        thread.start()
    try:
        while True:
            with lock:
                lock.wait_for(lambda: len(waiting) == len(stepping))
                if not stepping:
                    break
                batch = sorted(waiting)
                waiting.clear()
            try:
                values = answer([runs[i] for i in batch])
            except Exception as error:  # every waiting run ends with it, then it is raised here
                values = [error] * len(batch)
            with lock:
                answers.update(zip(batch, values))
                lock.notify_all()
    except BaseException as error:  # an interrupt: end every run's step before it goes on up
        with lock:
            cancelled.append(error)
            lock.notify_all()
        raise
    finally:
        for thread in threads:
            thread.join()
    if errors:
        raise errors[0]


def _edge_weight(mask: torch.Tensor, band: float) -> torch.Tensor:
    """(1, 1, H, W) weights of a (1, 1, H, W) bool mask's pixels: 1/4 on its edge rising linearly
    with the distance from the edge (OpenCV's exact Euclidean distance transform) to 1 at ``band``
    pixels in."""
    import cv2

    m = mask[0, 0].detach().cpu().numpy().astype("uint8")
    dist = cv2.distanceTransform(m, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)  # 1 on the edge pixels
    w = 0.25 + 0.75 * ((dist - 1.0) / max(band, 1e-6)).clip(0.0, 1.0)
    return torch.from_numpy(w).to(mask.device)[None, None]


def _off_holes(points: torch.Tensor, camera, holes: torch.Tensor) -> torch.Tensor:
    """(B, Q) weights of (B, Q, 3) world points seen by one camera: 0 where a point projects into a
    ``holes`` (H, W) pixel (nearest pixel), else 1."""
    uv = camera.project(points.reshape(1, -1, 3).to(camera.dtype))[0]  # (B Q, 2) pixel coordinates
    h, w = holes.shape
    x = uv[:, 0].round().long()
    y = uv[:, 1].round().long()
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    hit = torch.zeros(len(uv), dtype=torch.bool, device=points.device)
    hit[inside] = holes[y[inside], x[inside]]
    return (~hit).to(points.dtype).reshape(points.shape[:2])


def _as_landmarks(matches, template: Template) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(corners (M, 3), barycentrics (M, 3), world points (1, M, 3)) of the matches with depth."""
    ok = matches.has_depth
    return (template.faces[torch.as_tensor(matches.faces[ok], dtype=torch.long)],
            torch.as_tensor(matches.bary[ok], dtype=torch.float32),
            torch.as_tensor(matches.points[ok], dtype=torch.float32)[None])


def _scaled_camera(camera, factor: int):
    """The camera of images downsampled by ``factor`` (pixel centres stay at integers)."""
    return camera.scaled(1.0 / factor, width=camera.width // factor, height=camera.height // factor)


def _images(obs: Observation, factor: int) -> dict[str, torch.Tensor]:
    """Observation images (1, C, H/f, W/f): masked means of the valid pixels in each f x f block."""
    import torch.nn.functional as F

    rgb, depth, normals, mask = obs.rgb[None], obs.depth[None], obs.normals[None], obs.mask[None]
    if factor == 1:
        return {"rgb": rgb, "depth": depth, "normals": normals, "mask": mask}
    h, w = (obs.height // factor) * factor, (obs.width // factor) * factor
    crop = lambda x: x[..., :h, :w].to(torch.float32)  # noqa: E731
    m = crop(mask)
    valid = crop((depth > 0) & mask)
    pool = lambda x: F.avg_pool2d(x, factor)  # noqa: E731
    count = pool(valid).clamp(min=1e-6)
    normals_c = pool(crop(normals) * valid)
    return {
        "rgb": pool(crop(rgb)),
        "depth": pool(crop(depth) * valid) / count * (pool(valid) > 0.5),
        "normals": normals_c / normals_c.norm(dim=1, keepdim=True).clamp(min=1e-6),
        "mask": pool(m) > 0.5,
    }

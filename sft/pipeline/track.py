"""Tracking a manipulated cloth over a sequence of frames: :func:`track`.

The first frame is fitted by a single-frame method (``hybrid``). Every later frame starts from a
prediction of the motion model (the previous estimate moved on by a share of its last step: of
the shares tried, the one whose prediction's silhouette overlaps the frame's mask most), is
refined briefly against the frame (by default a few Gauss-Newton steps on depth, silhouette,
optical-flow, edge, bending and temporal residuals, :func:`sft.refine.gauss_newton.gauss_newton`;
or 12 L-BFGS iterations of ``hybrid``'s objective through the splat renderer,
:func:`sft.refine.refine`, with a ``temporal`` term that ties it to the prediction), and is scored
on the frame (:func:`sft.pipeline.quality.fit_quality`: silhouette IoU, depth residual, stretch).
A frame that shows no motion keeps the last estimate (the first such frame refines the resting
cloth once). A frame the prediction overlaps too little, or whose tracked estimate scores poorly,
is fitted again by the single-frame method (a re-initialisation, logged per frame with its
reasons; of a poorly scored one the better of the two is kept), so the tracker does not drift
away silently.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from sft.errors import InputError
from sft.observation import Observation
from sft.pipeline.hybrid import HybridSettings, estimate_hybrid
from sft.pipeline.quality import QualitySettings, fit_quality, mask_iou
from sft.refine.gauss_newton import GaussNewtonSettings, gauss_newton
from sft.refine.losses import WIDE_WEIGHTS
from sft.refine.refine import RefineSettings, refine, refine_steps
from sft.render.splat import SplatSettings
from sft.result import FitResult
from sft.settings import Settings, check_bool, check_choice, check_int, check_range
from sft.template import Template

__all__ = ["MOTION_MODELS", "SOLVERS", "TRACK_WEIGHTS", "TrackSettings", "sequence_folders", "track"]

MOTION_MODELS = ("constant-velocity", "static")
SOLVERS = ("gauss-newton", "render")

# hybrid's weights (the wide-reach terms included) with the temporal term; no landmarks (no
# texture matches per frame: the flow correspondences from the prediction's render take their place).
TRACK_WEIGHTS = replace(WIDE_WEIGHTS, landmarks=0.0, temporal=2.0)


@dataclass(frozen=True)
class TrackSettings(Settings):
    """Settings of :func:`track`.

    Attributes:
        first: the single-frame method (``hybrid``) for the first frame and the re-initialisations.
        solver: how a tracked frame is refined from its prediction: ``'gauss-newton'``, a few
            Gauss-Newton steps on geometric residuals (depth, silhouette, optical flow, edge
            lengths, bending and temporal terms; :func:`sft.refine.gauss_newton.gauss_newton`,
            settings ``gauss_newton``), or ``'render'``, an L-BFGS refinement through the splat
            renderer (:func:`sft.refine.refine`, settings ``refine``).
        gauss_newton: the ``'gauss-newton'`` solver's settings.
        refine: the ``'render'`` solver's settings: each frame's refinement from the prediction: 12 L-BFGS iterations of hybrid's
            objective in its smoothing metric (``precondition=0.5``; the ``wide`` terms, flow
            correspondences every 5 iterations, the wide-reach terms faded out by 60%) without
            landmarks, plus the ``temporal`` term (weight ``weights.temporal``) towards the
            prediction; 4 splat samples per face (``splat.subdivision=2``) and 400 observed points
            in the Chamfer term (a frame starts near its answer).
        motion: ``'constant-velocity'``: the prediction is the last estimate plus ``damping`` times
            its last step; ``'static'``: the last estimate.
        damping: the share of the last step carried into the prediction, in [0, 1].
        dampings: other shares tried beside ``damping`` (each in [0, 1]): of the predictions they
            make, the one whose exact render's silhouette overlaps the frame's observed mask most
            is refined (``info['damping']`` says which; ``damping`` wins a tie). A cloth that moves
            on steadily is followed further, one that stops or turns is not thrown past where it
            is; each costs one exact render a frame. Empty: ``damping`` alone. The default tries
            0.4, 0.7 and 1.0.
        min_prediction_iou: a frame whose observed mask the prediction's silhouette overlaps by
            less than this IoU is re-initialised without being tracked: the cloth moved further
            than a refinement follows, or the frame shows something else (in (0, 1]; the
            prediction from the true shapes of simulated sequences overlaps by 0.89 or more).
        still: a frame whose observed mask overlaps the previous frame's by an IoU of at least
            0.995 and whose depth differs from it by at most ``still`` shorter sides (the median
            over 8 x 8 pixel blocks of the mean change over the pixels with depth in both, so
            that a sensor's noise averages out; against the previous frame that was refined, so
            that a slow drift adds up) shows the cloth where it was: the last estimate
            is kept without a refinement (``info['still']``); 0: every frame is refined.
        settle: when the cloth comes to rest (the first still frame after a refined one), refine
            the last estimate once with the single-frame method's refinement (``first.refine``,
            with texture-match landmarks when ``first.landmarks``): the time a cloth at rest leaves
            goes into the estimate the following still frames keep (``info['settled']``).
        settle_evaluations: 0 (the default): the settling refinement runs whole in the first
            still frame. N > 0: it makes about N renders per still frame (whole steps, L-BFGS
            phases, until it has made N in the frame) and goes on in the next still frame from
            where it stopped (``info['settling']``), so that no frame waits for all of it; each
            frame keeps its estimate so far (:class:`~sft.refine.refine.RefineStep`: the one it
            started from until its objective is fixed, then its best), and a frame that shows
            motion again ends it there. That bounds the time of a still frame, and costs
            accuracy where the cloth rests for fewer frames than the refinement needs.
        resettle: the resting cloth is refined again (``settle``) only once its estimate has moved
            from where the last settling (or re-initialisation) left it by more than this mean
            vertex distance, in shorter sides; a frame showing a little motion between still ones
            (a cloth creeping to rest) is tracked without starting another, which would move the
            estimate once more and keep that frame waiting. 0: every tracked frame does.
        quality: the scores below which a tracked frame is re-initialised
            (:class:`~sft.pipeline.quality.QualitySettings`).
        reinit: re-initialise poorly scored frames (False: never; each frame's score is still
            recorded).
        repair: before a poorly scored tracked frame is re-initialised, refine its tracked
            estimate with the single-frame method's refinement (``first.refine``, with texture-match
            landmarks when ``first.landmarks``, as the settling does); when that scores well the
            frame keeps it (``info['repaired']``) and the single-frame method is not run. A tracked
            estimate knows which layer of a fold lies where, which one frame's fit often does not,
            and a single stretched edge or a slipped border is within a refinement's reach. Where
            the repaired estimate scores poorly too, the single-frame fit is made and the better
            scored of the two kept.
    """

    first: HybridSettings = HybridSettings()
    solver: str = "gauss-newton"
    gauss_newton: GaussNewtonSettings = GaussNewtonSettings()
    refine: RefineSettings = RefineSettings(optimizer="lbfgs", iterations=12, weights=TRACK_WEIGHTS, flow_every=5,
                                            wide_until=0.6, precondition=0.5, splat=SplatSettings(subdivision=2),
                                            max_points=400)
    motion: str = "constant-velocity"
    damping: float = 0.7
    dampings: tuple[float, ...] = (0.4, 1.0)
    min_prediction_iou: float = 0.6
    still: float = 0.0005
    settle: bool = True
    settle_evaluations: int = 0
    resettle: float = 0.02
    quality: QualitySettings = QualitySettings()
    reinit: bool = True
    repair: bool = True

    def _check(self) -> None:
        check_choice("motion", self.motion, MOTION_MODELS)
        check_choice("solver", self.solver, SOLVERS)
        check_range("damping", self.damping, 0.0, 1.0)
        if not isinstance(self.dampings, (tuple, list)):
            raise InputError(f"dampings must be a tuple of shares in [0, 1], got {self.dampings!r}")
        for d in self.dampings:
            check_range("dampings", d, 0.0, 1.0)
        check_range("min_prediction_iou", self.min_prediction_iou, 0.0, 1.0)
        check_range("still", self.still, 0.0, 1.0)
        check_bool("settle", self.settle)
        check_int("settle_evaluations", self.settle_evaluations, minimum=0)
        check_range("resettle", self.resettle, 0.0, 1.0)
        check_bool("reinit", self.reinit)
        check_bool("repair", self.repair)
        for name, cls in (("first", HybridSettings), ("gauss_newton", GaussNewtonSettings), ("refine", RefineSettings),
                          ("quality", QualitySettings)):
            if not isinstance(getattr(self, name), cls):
                raise InputError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")


def _load(frame, index: int, template: Template) -> Observation:
    """A frame as an observation: a folder is loaded as `sft fit` loads it (without mask.png the
    cloth is segmented on the table plane when the depth holds one)."""
    if isinstance(frame, Observation):
        return frame
    if callable(getattr(frame, "load", None)):  # a lazy frame (a camera's files: sft.rgbd.sequence.RawSequence)
        try:
            obs = frame.load()
        except InputError as exc:
            raise InputError(f"{_name(frame, index)} failed to load: {exc}") from exc
        except (OSError, ValueError) as exc:
            raise InputError(f"{_name(frame, index)} failed to load: {type(exc).__name__}: {exc}") from exc
        if not isinstance(obs, Observation):
            raise TypeError(f"frame {index}: load() gave {type(obs).__name__}, not an sft.Observation")
        return obs
    if isinstance(frame, (str, os.PathLike)):
        try:
            obs = Observation.load(frame)
            if not (Path(frame) / "mask.png").is_file():
                from sft.rgbd.posed import masked_posed_observation

                obs, _ = masked_posed_observation(obs, template, normals_from_depth=not (Path(frame) / "normals.png").is_file())
            return obs
        except InputError as exc:
            raise InputError(f"frame {index} ({frame}) failed to load: {exc}") from exc
        except (OSError, ValueError) as exc:  # a torn or unreadable file
            raise InputError(f"frame {index} ({frame}) failed to load: {type(exc).__name__}: {exc}") from exc
    raise TypeError(f"frame {index}: expected an sft.Observation or an observation folder, got {type(frame).__name__}")


def _name(frame, index: int) -> str:
    if isinstance(frame, (str, os.PathLike)):
        return f"frame {index} ({Path(frame).name})"
    name = getattr(frame, "name", None)
    return f"frame {index} ({name})" if isinstance(name, str) else f"frame {index}"


def _same_camera(a: Observation, b: Observation) -> str | None:
    """Why ``b`` was seen by another camera than ``a``, or None."""
    if (a.height, a.width) != (b.height, b.width):
        return f"its images are {b.width} x {b.height}, the first frame's {a.width} x {a.height}"
    ka, kb = a.camera.intrinsics.reshape(-1, 3, 3)[0].double(), b.camera.intrinsics.reshape(-1, 3, 3)[0].double()
    if not torch.allclose(ka, kb, rtol=1e-4, atol=1e-3):
        return "its camera intrinsics differ from the first frame's"
    pa, pb = a.camera.world_to_camera.reshape(-1, 4, 4)[0].double(), b.camera.world_to_camera.reshape(-1, 4, 4)[0].double()
    if not torch.allclose(pa, pb, rtol=1e-4, atol=1e-4):
        return "its camera pose differs from the first frame's (a tracked sequence is seen by one fixed camera)"
    return None


def track(frames: Iterable[Observation | str | os.PathLike], template: Template, settings: TrackSettings | None = None,
          *, previous: Sequence[torch.Tensor] = (), skip_bad_frames: bool = False,
          progress: bool = False) -> Iterator[FitResult]:
    """Track the cloth over ``frames``, yielding each frame's result as soon as it is ready.

    Args:
        frames: observations in time order, all seen by one fixed camera: ``sft.Observation``,
            observation folders, or lazy frames (objects with ``load()`` giving an observation,
            and a ``name``: the frames of a camera's RGB-D files, :class:`sft.rgbd.sequence.RawSequence`),
            loaded one at a time.
        template: the cloth's template.
        settings: :class:`TrackSettings` (its defaults when None).
        previous: the estimates (each (V, 3)) of up to two frames just before ``frames``, older
            first: the track goes on from them (the first frame is tracked, not fitted alone), as
            when a stopped track is resumed.
        skip_bad_frames: a frame that fails to load or was seen by another camera is skipped (its
            result has ``success`` False, the motion model's prediction as its vertices and
            ``info['skipped']`` the reason) instead of stopping the track.
        progress: show a progress bar.

    Yields:
        one :class:`~sft.result.FitResult` per frame, ``method='track'``: ``vertices`` (V, 3);
        ``info``: ``frame`` (its index), ``reinitialised`` (the single-frame method fitted it),
        ``reasons`` (why: the first frame, a prediction that overlaps the observed mask too little,
        or the tracked estimate's failed scores), ``prediction_iou`` (that overlap), ``damping``
        (the share of the last step in the prediction refined, :attr:`TrackSettings.dampings`),
        ``still`` (the frame showed no motion: the last estimate kept, see ``TrackSettings.still``),
        ``settled`` (the resting cloth's refinement finished in this frame, ``TrackSettings.settle``),
        ``settling`` (it made ``TrackSettings.settle_evaluations`` renders here and goes on in the
        next still frame), ``settling_ended`` (the frame showed motion before it finished: the
        resting estimate so far stood), ``rested`` (a tracked frame that left the estimate within
        ``TrackSettings.resettle`` of its last resting refinement: no new one at the next rest),
        ``repaired`` (the tracked estimate scored poorly and its refinement by the single-frame
        method's refinement was kept, ``TrackSettings.repair``), ``quality`` (the kept estimate's
        :func:`~sft.pipeline.quality.fit_quality`), ``tracked_quality`` (the tracked estimate's,
        before a repair or a re-initialisation), ``seconds``, ``evaluations`` (renders of the
        frame's refinements, a repair's included; the Gauss-Newton solver's ray casts) and ``skipped``.

    Raises:
        InputError: (without ``skip_bad_frames``) a frame that fails to load or was seen by
            another camera or at another image size, named by its index (and folder); no frames.

    Example:
        >>> import sft
        >>> obs = sft.Observation.load(sft.example_path("towel"))
        >>> fast = sft.TrackSettings(first=sft.get_method("hybrid").settings().override({"refine.iterations": 5}))
        >>> results = list(sft.track([obs, obs], sft.Template.grid(), fast))
        >>> [r.info["reinitialised"] for r in results]
        [True, False]
    """
    from tqdm import tqdm

    s = TrackSettings() if settings is None else settings
    if not isinstance(s, TrackSettings):
        raise InputError(f"settings must be a TrackSettings, got {type(s).__name__}")
    if not isinstance(template, Template):
        raise TypeError(f"template must be an sft.Template, got {type(template).__name__}")
    previous = [torch.as_tensor(v, dtype=torch.float32) for v in previous]
    if len(previous) > 2 or any(v.shape != template.verts.shape for v in previous):
        raise InputError(f"previous must hold at most two estimates of shape {tuple(template.verts.shape)}, got "
                         f"{[tuple(v.shape) for v in previous]}")
    first_obs: Observation | None = None
    # the last two kept estimates (V, 3); ``before`` None after a (re)start
    last = previous[-1] if previous else None
    before = previous[-2] if len(previous) == 2 else None
    last_obs, last_quality = None, None
    # where the last settling or re-initialisation left the estimate (V, 3); None: the cloth has
    # moved since, and settles at its next rest
    rested = None
    settling: _Settling | None = None  # a settling refinement that goes on in the next still frame
    count = 0
    for index, frame in enumerate(tqdm(frames, disable=not progress, unit="frame")):
        count += 1
        start = time.perf_counter()
        prediction = None if last is None else _predict(last, before, s)
        try:
            obs = _load(frame, index, template)
            why = None if first_obs is None else _same_camera(first_obs, obs)
            if why is not None:
                raise InputError(f"{_name(frame, index)}: {why}")
        except InputError as exc:
            if not skip_bad_frames:
                raise
            vertices = template.verts.clone() if prediction is None else prediction
            if prediction is not None:  # the motion goes on through the skipped frame
                before, last = last, prediction
            yield FitResult(vertices=vertices, method="track", success=False, message=f"skipped: {exc}",
                            info={"frame": index, "skipped": str(exc), "reinitialised": False, "reasons": [],
                                  "quality": None, "tracked_quality": None, "evaluations": 0,
                                  "seconds": time.perf_counter() - start})
            continue
        first_obs = obs if first_obs is None else first_obs
        info: dict = {"frame": index, "skipped": None, "tracked_quality": None, "evaluations": 0,
                      "prediction_iou": None, "damping": None, "still": False, "settled": False,
                      "settling": False, "settling_ended": False, "rested": False, "repaired": False}
        restart = prediction is None  # no velocity across a (re)start
        if last is not None and last_obs is not None and s.still > 0 and _unchanged(last_obs, obs, s.still * template.shorter_side):
            # nothing moved: the last estimate stands (and the cloth is at rest: no velocity)
            message = "still: the frame shows no motion"
            if s.settle and rested is None:
                if settling is None:
                    settling = _Settling(obs, template, last, s)
                last, info["evaluations"], finished = settling.advance(s.settle_evaluations)
                last_quality = fit_quality(obs, template, last, s.quality)
                if finished:
                    settling = None
                    info["settled"], rested, message = True, last, message + "; the resting cloth refined once"
                else:
                    info["settling"], message = True, message + "; refining the resting cloth (it goes on in the next still frame)"
            info.update(still=True, reinitialised=False, reasons=[], quality=last_quality,
                        seconds=time.perf_counter() - start)
            before = last  # compared with the frame last refined, so that a slow drift adds up
            yield FitResult(vertices=last.clone(), method="track", message=message, info=info)
            continue
        if settling is not None:  # the cloth moves again: the resting estimate so far stands
            settling.close()
            settling = None
            info["settling_ended"] = True
        if prediction is not None:
            prediction, info["damping"], overlap, hits = _choose_prediction(obs, template, last, before, s)
            info["prediction_iou"] = overlap
            if s.reinit and overlap < s.min_prediction_iou:
                prediction = None
        if prediction is None:
            vertices, quality = _single_frame(obs, template, s), None
            reasons = (["first frame"] if info["prediction_iou"] is None else
                       [f"the prediction's silhouette IoU {info['prediction_iou']:.3g} < {s.min_prediction_iou:g}: the "
                        "cloth moved further than the tracker follows, or the frame shows another scene"])
            info["reinitialised"], restart = True, True
        else:
            if s.solver == "gauss-newton":
                result = gauss_newton(obs, template, prediction, s.gauss_newton, prior=prediction, hits=hits)
            else:
                result = refine(obs, template, prediction, s.refine, prior=prediction)
            vertices, info["evaluations"] = result.vertices, result.evaluations
            quality = fit_quality(obs, template, vertices, s.quality)
            info["tracked_quality"], reasons = quality, list(quality["reasons"])
            info["reinitialised"] = False
            if reasons and s.reinit and s.repair:
                repaired = _repair(obs, template, vertices, s)
                repaired_quality = fit_quality(obs, template, repaired.vertices, s.quality)
                info["evaluations"] += repaired.evaluations
                if _better(repaired_quality, quality):
                    vertices, quality, info["repaired"] = repaired.vertices, repaired_quality, True
            if s.reinit and quality["quality"] != "good":  # tracked (and repaired) poorly
                fresh = _single_frame(obs, template, s)
                fresh_quality = fit_quality(obs, template, fresh, s.quality)
                info["reinitialised"] = True
                if _better(fresh_quality, quality):
                    vertices, quality, restart, info["repaired"] = fresh, fresh_quality, True, False
                else:
                    kept = "repaired" if info["repaired"] else "tracked"
                    reasons = reasons + [f"the single-frame fit scored no better: the {kept} estimate is kept"]
        if quality is None:
            quality = fit_quality(obs, template, vertices, s.quality)
        info.update(reasons=reasons, quality=quality, seconds=time.perf_counter() - start)
        before, last = (None if restart else last), vertices
        last_obs, last_quality = obs, quality
        # A frame fitted by the single-frame method needs no settling; after one that was tracked
        # the cloth settles again at its next rest, unless it has barely moved since the last.
        if info["reinitialised"]:
            rested = vertices
        elif s.resettle > 0 and rested is not None and not _moved_from(rested, vertices, s.resettle * template.shorter_side):
            info["rested"] = True
        else:
            rested = None
        if info["reinitialised"]:
            message = "re-initialised: " + "; ".join(reasons)
        elif info["repaired"]:
            message = ("tracked; repaired (the single-frame method's refinement of the tracked estimate, which scored "
                       "poorly: " + "; ".join(reasons) + ")")
        else:
            message = "tracked"
        yield FitResult(vertices=vertices, method="track", message=message, info=info)
    if count == 0:
        raise InputError("no frames to track: the sequence is empty")


def _moved_from(rested: torch.Tensor, vertices: torch.Tensor, tolerance: float) -> bool:
    """Whether ``vertices`` (V, 3) lie further than ``tolerance`` (mean vertex distance) from
    ``rested`` (V, 3)."""
    return float((vertices - rested).norm(dim=-1).mean()) > tolerance


def _unchanged(a: Observation, b: Observation, depth_tolerance: float) -> bool:
    """Whether ``b`` shows what ``a`` showed: masks of IoU >= 0.995 and a depth change of at most
    ``depth_tolerance``: the median, over 8 x 8 pixel blocks at least half covered by pixels with
    depth in both, of the block's mean change (a sensor's per-pixel noise averages out in a block,
    a moving cloth's change does not)."""
    import torch.nn.functional as F

    ma, mb = a.mask[0].cpu(), b.mask[0].cpu()
    if mask_iou(ma, mb) < 0.995:
        return False
    da, db = a.depth[0].cpu().float(), b.depth[0].cpu().float()
    both = (ma & mb & (da > 0) & (db > 0)).float()
    sums = F.avg_pool2d(((da - db) * both)[None, None], _STILL_BLOCK, ceil_mode=True)[0, 0]
    counts = F.avg_pool2d(both[None, None], _STILL_BLOCK, ceil_mode=True)[0, 0]
    full = counts >= 0.5
    if not full.any():
        return False
    return float((sums[full] / counts[full]).abs().median()) <= depth_tolerance


_STILL_BLOCK = 8


def _silhouette_iou(obs: Observation, template: Template, verts: torch.Tensor):
    """IoU of the exact render's silhouette of ``verts`` (V, 3) and the observed mask, and the
    ray hits (:class:`~sft.render.raycast.Hits`) it came from."""
    from sft.render.raycast import raycast_hits

    hits = raycast_hits(verts, template.faces, obs.camera)
    return mask_iou(torch.from_numpy(hits.mask), obs.mask[0].cpu()), hits


def _predict(last: torch.Tensor, before: torch.Tensor | None, s: TrackSettings, damping: float | None = None) -> torch.Tensor:
    """(V, 3) the motion model's prediction for the next frame (with ``damping``, else ``s.damping``)."""
    if before is None or s.motion == "static":
        return last.clone()
    return last + (s.damping if damping is None else damping) * (last - before)


def _choose_prediction(obs: Observation, template: Template, last: torch.Tensor, before: torch.Tensor | None,
                       s: TrackSettings):
    """The prediction to refine, its damping (None without a velocity), its silhouette IoU with
    the frame's mask and its ray hits: of ``s.damping`` and ``s.dampings``, the best overlapping
    (the first of a tie)."""
    moving = before is not None and s.motion == "constant-velocity"
    shares = [s.damping, *s.dampings] if moving else [None]
    best = None
    for share in dict.fromkeys(shares):  # each share once, in order
        candidate = _predict(last, before, s, share)
        overlap, hits = _silhouette_iou(obs, template, candidate)
        if best is None or overlap > best[2]:
            best = (candidate, share, overlap, hits)
    return best


def _first_matches(obs: Observation, template: Template, s: TrackSettings):
    """The texture matches the single-frame method's refinement uses (None without landmarks)."""
    from sft.classical.matching import texture_matches

    return texture_matches(obs, template, s.first.matching) if s.first.landmarks else None


def _repair(obs: Observation, template: Template, verts: torch.Tensor, s: TrackSettings):
    """The single-frame method's refinement (:class:`~sft.refine.refine.RefineResult`) of a
    poorly scored tracked estimate ``verts`` (V, 3), with texture matches when it uses them."""
    return refine(obs, template, verts, s.first.refine, matches=_first_matches(obs, template, s))


class _Settling:
    """The resting cloth's estimate refined by the single-frame method's refinement (with texture
    matches when it uses them), a few steps at a time (:func:`sft.refine.refine_steps`)."""

    def __init__(self, obs: Observation, template: Template, verts: torch.Tensor, s: TrackSettings):
        self.steps = refine_steps(obs, template, verts, s.first.refine, matches=_first_matches(obs, template, s))
        self.evaluations = 0

    def advance(self, budget: int) -> tuple[torch.Tensor, int, bool]:
        """Steps until ``budget`` renders were made in this call (at least one step; 0: to the end):
        the (V, 3) estimate so far, the renders made and whether the refinement has finished."""
        start = self.evaluations
        while True:
            step = next(self.steps)
            self.evaluations = step.evaluations
            if step.result is not None:
                return step.result.vertices, self.evaluations - start, True
            if budget and self.evaluations - start >= budget:
                return step.vertices, self.evaluations - start, False

    def close(self) -> None:
        self.steps.close()


def _single_frame(obs: Observation, template: Template, s: TrackSettings) -> torch.Tensor:
    result = estimate_hybrid(obs, template, s.first)
    return result.vertices


def _better(a: dict, b: dict) -> bool:
    """Whether quality ``a`` beats ``b``: good over poor, then the higher silhouette IoU."""
    return (a["quality"] == "good", a["silhouette_iou"]) > (b["quality"] == "good", b["silhouette_iou"])


def sequence_folders(folder: str | os.PathLike) -> list[Path]:
    """The observation folders of a sequence, in frame order: the subfolders of ``folder`` whose
    names end in a frame number (``frame_0007``, ``7``), sorted by it.

    Raises:
        InputError: ``folder`` missing or without numbered subfolders, two folders with one
            number, or a gap in the numbering (naming the missing frame).
    """
    from sft.rgbd.sequence import consecutive_frames, numbered_paths

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: not a folder; expected a folder of numbered observation folders (frame_0000, ...)")
    numbered = numbered_paths(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith("."))
    if not numbered:
        raise InputError(f"{folder}: no frames: expected subfolders named with a frame number (frame_0000, frame_0001, ...)")
    return [numbered[n] for n in consecutive_frames(numbered, folder)]

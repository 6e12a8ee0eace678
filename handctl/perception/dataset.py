"""Training renders for the depth-to-pose network: simulated frames, crops and joint labels.

Frames come from :class:`handctl.sim.world.SimWorld` exactly as a recorded take makes them (the
same scene: hand, forearm, upper arm, room, occluder, sensor noise), over many training
subjects (``train-NNNN``; evaluation uses ``eval-`` and ``ci-`` names, never seen here), the
``free``, ``occlusion`` and ``protocol`` motions (ICVL finger motion when the data is present)
and, for a share of the frames, random hand angles within ``ANGLE_LIMITS``. Each frame is
cropped by the inference crop (:func:`handctl.perception.crop.crop_hand`) with a small jitter,
so the network sees what it will see. This is the one place of the perception package that
uses simulator truth: the labels.

With ``mesh_fraction`` > 0 a share of each take's frames is rendered instead from random scenes of
the skinned hand mesh (:mod:`handctl.sim.hand_scenes`: the subject's bone lengths, head-mounted and
third-person frontal viewpoints, palm and back, left hands mirrored, forearm, sleeve, torso,
table, held objects, the other hand), each frame with the noise of a camera drawn from
``noise_models`` (:meth:`handctl.sim.depth_render.DepthNoise.preset`). With
``negative_fraction`` > 0 a share of the frames holds no hand at all (a torso, a forearm whose
hand is out of view, a table, an object); their crop is what the inference crop picks in them (or
a random surface point when it finds nothing), with every heatmap target zero and the joint
labels far outside the crop (``joints_n`` = :data:`NEGATIVE_JOINT_N`, ``joints_Sc`` NaN,
``view_state`` OUT_OF_VIEW), so that the network's confidence learns to be low where no hand
is. Both default to 0: the renders of the shipped weights.

Samples are generated in chunks of takes, each chunk deterministic from the seed and its index
and cached under the output folder in a file named by the config and the takes it holds, so chunks
can be built in parallel, a rerun reuses them and a larger ``n_takes`` only renders the new takes.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handctl.checkpoint import load_npz
from handctl.config.fields import doc_field
from handctl.errors import ConfigError, HandctlError
from handctl.parallel.engine import Engine, make_engine
from handctl.perception.crop import HandCrop
from handctl.sim.depth_render import (
    CAMERA_NOISE_PRESETS,
    DepthNoise,
    DepthRender,
    Surface,
    render_depth,
)
from handctl.sim.hand_scenes import VIEWS

#: Scenarios whose motions provide poses and viewpoints.
SCENARIOS = ("free", "occlusion", "protocol")
#: Peak of the 2-D heatmap target of a joint hidden by the hand itself.
SELF_OCCLUDED_WEIGHT = 0.5
#: Crop-normalised position given to every joint of a negative (hand-free) sample: far outside
#: the crop, so that its 3-D heatmap and offset targets are empty too.
NEGATIVE_JOINT_N = 10.0


@dataclasses.dataclass
class DataConfig:
    """What the training renders cover."""

    subject_prefix: str = doc_field("train", "subjects are named PREFIX-NNNN (never eval-/ci-)")
    n_takes: int = doc_field(200, "simulated takes (one subject each, scenarios in turn)")
    frames_per_take: int = doc_field(80, "frames drawn at random times of each take")
    take_duration_s: float = doc_field(40.0, "length of each simulated take, s")
    random_pose_fraction: float = doc_field(
        0.3, "share of frames whose hand angles are drawn uniformly within ANGLE_LIMITS"
    )
    jitter_m: float = doc_field(0.015, "crop centre jitter, uniform +- per axis, m")
    takes_per_chunk: int = doc_field(12, "takes per cached chunk file")
    seed: int = doc_field(0, "seed of the takes, frame times, poses and noise")
    mesh_fraction: float = doc_field(
        0.0,
        "share of each take's frames rendered from skinned-mesh scenes (handctl.sim.hand_scenes)",
    )
    mesh_view: str = doc_field("any", "viewpoints of the mesh scenes: egocentric, frontal or any")
    mesh_posture_prob: float = doc_field(
        0.0,
        "probability that a mesh hand holding nothing takes a motion-library posture (perturbed) "
        "instead of uniform angles",
    )
    mesh_open_prob: float = doc_field(
        0.0,
        "probability that a mesh hand holding nothing and not taking a library posture is an "
        "open hand (most digits near full extension, abductions over their whole range)",
    )
    mesh_left_fraction: float = doc_field(
        0.2,
        "share of mesh hands that are left hands (the right mesh mirrored, labels mirrored too); "
        "0 trains a right-hand network that sees left hands by mirroring the frame "
        "(DepthPoseEstimator hand='left')",
    )
    negative_fraction: float = doc_field(
        0.0, "share of each take's frames with no hand in view (all heatmap targets zero)"
    )
    noise_models: str = doc_field(
        "d435,kinect_v1,d4xx,sr300",
        "camera noise presets drawn per mesh or negative frame, comma-separated",
    )

    def __post_init__(self) -> None:
        shares = (
            self.mesh_fraction,
            self.negative_fraction,
            self.mesh_posture_prob,
            self.mesh_open_prob,
            self.mesh_left_fraction,
        )
        if not all(0.0 <= x <= 1.0 for x in shares):
            raise ConfigError(
                "data mesh_fraction, negative_fraction, mesh_posture_prob, mesh_open_prob and "
                "mesh_left_fraction "
                f"must lie in [0, 1], got {', '.join(f'{x:g}' for x in shares)}"
            )
        if self.mesh_fraction + self.negative_fraction > 1.0:
            raise ConfigError("data mesh_fraction + negative_fraction must not exceed 1")
        if self.mesh_view not in VIEWS:
            raise ConfigError(f"data mesh_view must be one of {VIEWS}, got {self.mesh_view!r}")
        unknown = set(self.noise_models.split(",")) - set(CAMERA_NOISE_PRESETS)
        if unknown:
            raise ConfigError(
                f"data noise_models has unknown presets {sorted(unknown)}; "
                f"choose from {CAMERA_NOISE_PRESETS}"
            )


@dataclasses.dataclass(frozen=True)
class Samples:
    """A set of training samples.

    Attributes
    ----------
    crops : ndarray, shape (N, S, S), float16
        Normalised crops.
    joints_n : ndarray, shape (N, 23, 3), float32
        True joints in crop-normalised coordinates.
    heat_weight : ndarray, shape (N, 23), float32
        Peak of each joint's 2-D heatmap target (1 seen, 0.5 self-occluded, 0 hidden).
    joints_Sc : ndarray, shape (N, 23, 3), float32, m
        True joints in the camera frame.
    centre_uvz : ndarray, shape (N, 3), float64
        Crop centres (u px, v px, z m).
    size_px : ndarray, shape (N,), float64
        Crop window sides, px.
    view_state : ndarray, shape (N,), int8
        :class:`handctl.session.samples.ViewState` of each frame.
    """

    crops: np.ndarray
    joints_n: np.ndarray
    heat_weight: np.ndarray
    joints_Sc: np.ndarray
    centre_uvz: np.ndarray
    size_px: np.ndarray
    view_state: np.ndarray

    def __len__(self) -> int:
        return int(self.crops.shape[0])

    @staticmethod
    def concat(parts: list[Samples]) -> Samples:
        """All samples of ``parts`` in order."""
        fields = [f.name for f in dataclasses.fields(Samples)]
        return Samples(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in fields})

    def save(self, path: Path) -> None:
        """Write the samples to an ``.npz`` file."""
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **dataclasses.asdict(self))
        tmp.replace(path)

    @staticmethod
    def load(path: Path) -> Samples:
        """Read samples written by :meth:`save` (ConfigError: damaged, or holding pickles)."""
        data = load_npz(path, what="training cache")
        names = [f.name for f in dataclasses.fields(Samples)]
        if missing := [n for n in names if n not in data]:
            raise ConfigError(f"training cache {path} lacks {', '.join(missing)}; delete it")
        return Samples(**{n: data[n] for n in names})


def heat_weights(
    joints_Sc: np.ndarray, visible: np.ndarray, labels: np.ndarray, intrinsics: object
) -> np.ndarray:
    """Peak of each joint's 2-D heatmap target, shape (23,) float32.

    1 for joints the camera sees, :data:`SELF_OCCLUDED_WEIGHT` for joints behind the hand
    itself (still placed by the hand's shape), 0 for joints behind an occluder or outside
    the image (nothing in the frame says where they are).
    """
    h, w = labels.shape
    uv = intrinsics.project(joints_Sc)  # type: ignore[attr-defined]
    inside = intrinsics.in_view(joints_Sc) & (joints_Sc[:, 2] > 0.05)  # type: ignore[attr-defined]
    u = np.clip(np.round(np.nan_to_num(uv[:, 0])).astype(int), 0, w - 1)
    v = np.clip(np.round(np.nan_to_num(uv[:, 1])).astype(int), 0, h - 1)
    behind_occluder = labels[v, u] == Surface.OCCLUDER
    weight = np.where(visible, 1.0, SELF_OCCLUDED_WEIGHT)
    weight = np.where(inside & ~behind_occluder, weight, 0.0)
    return weight.astype(np.float32)


def take_subject(config: DataConfig, take: int) -> str:
    """The simulated subject whose hand take number ``take`` renders (``PREFIX-NNNN``)."""
    return f"{config.subject_prefix}-{take:04d}"


def rendered_subjects(config: DataConfig) -> frozenset[str]:
    """Every subject whose hand the renders of ``config`` show (a network trained on them has
    seen these hands)."""
    return frozenset(take_subject(config, take) for take in range(config.n_takes))


def _frame_counts(config: DataConfig) -> tuple[int, int, int]:
    """Frames of a take from the simulated world, from mesh scenes and without a hand."""
    n_mesh = round(config.frames_per_take * config.mesh_fraction)
    n_neg = round(config.frames_per_take * config.negative_fraction)
    return config.frames_per_take - n_mesh - n_neg, n_mesh, n_neg


class _Collector:
    """Samples of one take, appended frame by frame."""

    def __init__(self) -> None:
        self.out: dict[str, list[np.ndarray]] = {f.name: [] for f in dataclasses.fields(Samples)}

    def add(
        self,
        crop: HandCrop,
        image: np.ndarray,
        joints_n: np.ndarray,
        heat: np.ndarray,
        joints_Sc: np.ndarray,
        view: int,
    ) -> None:
        """One sample: ``image`` (S, S) normalised crop, ``joints_n`` (23, 3) crop-normalised
        labels, ``heat`` (23,) heatmap peaks, ``joints_Sc`` (23, 3) m, ``view`` a ViewState."""
        self.out["crops"].append(image.astype(np.float16))
        self.out["joints_n"].append(joints_n.astype(np.float32))
        self.out["heat_weight"].append(heat.astype(np.float32))
        self.out["joints_Sc"].append(joints_Sc.astype(np.float32))
        self.out["centre_uvz"].append(crop.centre_uvz)
        self.out["size_px"].append(np.float64(crop.size_px))
        self.out["view_state"].append(np.int8(view))

    def samples(self) -> Samples | None:
        if not self.out["crops"]:
            return None
        return Samples(**{k: np.stack(v) for k, v in self.out.items()})


def render_take(config: DataConfig, take: int, input_size: int) -> Samples | None:
    """Samples of one simulated take (None when no frame of it shows a hand-like blob)."""
    import dataclasses as dc

    from handctl.body.hand import sample_angles
    from handctl.config.rig import SimConfig
    from handctl.perception.crop import crop_hand
    from handctl.sim.world import SimWorld, joint_visibility

    name = take_subject(config, take)
    n_world, n_mesh, n_neg = _frame_counts(config)
    collect = _Collector()
    if n_world > 0:
        scenario = SCENARIOS[take % len(SCENARIOS)]
        rng = np.random.default_rng([config.seed, take, 7])
        world = SimWorld(
            SimConfig(subject=name, scenario=scenario, seed=int(config.seed * 100_003 + take)),
            config.take_duration_s,
        )
        times = np.sort(rng.uniform(0.0, config.take_duration_s, n_world))
        states = world.motion.at(times)
        random_pose = rng.random(len(times)) < config.random_pose_fraction
        angles = np.where(random_pose[:, None], sample_angles(rng, len(times)), states.hand_angles)
        states = dc.replace(states, hand_angles=angles)
        joints_Sc = states.to_camera(states.hand_joints_G(world.subject.hand))
        intr = world.intrinsics
        for i in range(len(times)):
            frame = render_depth(world.scene(states[i], joints_Sc[i]), intr, rng)
            visible, view = joint_visibility(joints_Sc[i], frame.depth_mm, frame.labels, intr)
            jitter = rng.uniform(-config.jitter_m, config.jitter_m, 3)
            crop, image = crop_hand(frame.depth_mm, intr, input_size=input_size, jitter_Sc=jitter)
            if not crop.found:
                continue
            heat = heat_weights(joints_Sc[i], visible, frame.labels, intr)
            collect.add(crop, image, crop.from_camera(joints_Sc[i]), heat, joints_Sc[i], int(view))
    if n_mesh or n_neg:
        _render_scenes(config, take, input_size, n_mesh, n_neg, collect)
    return collect.samples()


def _render_scenes(
    config: DataConfig, take: int, input_size: int, n_mesh: int, n_neg: int, collect: _Collector
) -> None:
    """Append ``n_mesh`` skinned-mesh frames and ``n_neg`` hand-free frames of take ``take``."""
    from handctl.body.hand import N_JOINTS
    from handctl.geometry.camera import realsense_d435_depth
    from handctl.perception.crop import crop_at, crop_hand, training_crop
    from handctl.session.samples import ViewState
    from handctl.sim.hand_scenes import SceneOptions, sample_empty_scene, sample_hand_scene
    from handctl.sim.subject import Subject
    from handctl.sim.world import joint_visibility

    rng = np.random.default_rng([config.seed, take, 11])
    # Every frame is rendered in the D435 depth geometry the samples' pixel coordinates refer to;
    # the camera presets carry their own noise mechanisms (see DepthNoise.kinect_v1).
    intr = realsense_d435_depth()
    noises = [DepthNoise.preset(n) for n in config.noise_models.split(",")]
    shape = Subject.from_name(take_subject(config, take)).hand
    options = SceneOptions(
        view=config.mesh_view,
        posture_prob=config.mesh_posture_prob,
        open_prob=config.mesh_open_prob,
        left_fraction=config.mesh_left_fraction,
    )
    for _ in range(n_mesh):
        drawn = sample_hand_scene(rng, shape, options)
        noise = _camera_for(drawn.joints_Sc, noises, rng)
        frame = render_depth(drawn.scene, intr, rng, noise)
        if not _sensed(frame):
            continue
        visible, view = joint_visibility(drawn.joints_Sc, frame.depth_mm, frame.labels, intr)
        jitter = rng.uniform(-config.jitter_m, config.jitter_m, 3)
        crop, image = training_crop(
            frame.depth_mm, intr, drawn.joints_Sc.mean(axis=0), jitter, input_size=input_size
        )
        heat = heat_weights(drawn.joints_Sc, visible, frame.labels, intr)
        collect.add(
            crop, image, crop.from_camera(drawn.joints_Sc), heat, drawn.joints_Sc, int(view)
        )
    far = np.full((N_JOINTS, 3), NEGATIVE_JOINT_N)
    nothing = np.full((N_JOINTS, 3), np.nan)
    for _ in range(n_neg):
        frame = render_depth(
            sample_empty_scene(rng), intr, rng, noises[int(rng.integers(len(noises)))]
        )
        crop, image = crop_hand(frame.depth_mm, intr, input_size=input_size)
        if not crop.found:
            valid = np.flatnonzero(frame.depth_mm.ravel() > 0)
            if len(valid) == 0:
                continue
            v, u = np.divmod(int(valid[rng.integers(len(valid))]), intr.width)
            z = frame.depth_mm[v, u] * 1e-3
            centre = np.array([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
            crop, image = crop_at(frame.depth_mm, intr, centre, input_size=input_size)
        collect.add(crop, image, far, np.zeros(N_JOINTS), nothing, int(ViewState.OUT_OF_VIEW))


#: A rendered hand whose labelled pixels hold a valid depth at fewer than this share is no
#: training sample: the sensor did not see it (:func:`_sensed`).
MIN_SENSED_SHARE = 0.5


def _camera_for(
    joints_Sc: np.ndarray, noises: list[DepthNoise], rng: np.random.Generator
) -> DepthNoise:
    """A camera noise model drawn among those whose depth range holds the whole hand.

    A Kinect v1 reads nothing nearer than 0.45 m: a head-mounted view of a hand at 0.3 m through
    it would be a blank frame with a hand in its labels, which teaches the network to draw a
    confident hand where the camera saw none. No real sensor gives that pair, so a scene is
    seen only through the cameras that can see it (all of them when none can).
    """
    near, far = float(joints_Sc[:, 2].min()), float(joints_Sc[:, 2].max())
    fits = [n for n in noises if n.min_range_m + 0.02 < near and far < n.max_range_m]
    pool = fits or noises
    return pool[int(rng.integers(len(pool)))]


def _sensed(frame: DepthRender) -> bool:
    """Whether the camera saw the rendered hand: most of its pixels hold a valid depth."""
    hand = frame.labels == Surface.HAND
    n = int(hand.sum())
    return n > 0 and int((hand & (frame.depth_mm > 0)).sum()) >= MIN_SENSED_SHARE * n


def _chunk_takes(config: DataConfig, index: int) -> range:
    first = index * config.takes_per_chunk
    return range(first, min(first + config.takes_per_chunk, config.n_takes))


def _chunk_path(folder: Path, config: DataConfig, index: int, input_size: int) -> Path:
    # Named by the takes it holds, so that raising n_takes reuses every full chunk and
    # renders a short last chunk again instead of reusing it short.
    takes = _chunk_takes(config, index)
    return folder / (
        f"{config.subject_prefix}_s{config.seed}_n{config.frames_per_take}"
        f"_r{config.random_pose_fraction:g}_j{config.jitter_m:g}_i{input_size}"
        f"_d{config.take_duration_s:g}{_scene_tag(config)}"
        f"_takes{takes.start:04d}-{takes.stop - 1:04d}.npz"
    )


def _scene_tag(config: DataConfig) -> str:
    """Part of a chunk's name for the mesh and negative frames ('' without them, as before)."""
    if config.mesh_fraction == 0 and config.negative_fraction == 0:
        return ""
    noise = zlib.crc32(config.noise_models.encode()) & 0xFFFF
    # _wN: the scene renderer's version, bumped when the same options render other frames (2:
    # training_crop's windows; 3: broader fingers, the Kinect's edge spread; 4: each scene seen
    # through a camera whose range holds the hand, unseen hands left out).
    return (
        f"_m{config.mesh_fraction:g}{config.mesh_view[0]}_q{config.negative_fraction:g}"
        f"_c{noise:04x}_w4"
        + (f"_p{config.mesh_posture_prob:g}" if config.mesh_posture_prob else "")
        + (f"_o{config.mesh_open_prob:g}" if config.mesh_open_prob else "")
        + (f"_l{config.mesh_left_fraction:g}" if config.mesh_left_fraction != 0.2 else "")
    )


def build_chunk(config: DataConfig, index: int, folder: Path, input_size: int) -> Path:
    """Render (or reuse) chunk ``index`` and return its cached file."""
    path = _chunk_path(folder, config, index, input_size)
    if path.is_file():
        return path
    takes = _chunk_takes(config, index)
    parts = [s for s in (render_take(config, t, input_size) for t in takes) if s is not None]
    folder.mkdir(parents=True, exist_ok=True)
    Samples.concat(parts).save(path)
    return path


def _build_chunk_args(args: tuple[DataConfig, int, Path, int]) -> Path:
    return build_chunk(*args)


def build_dataset(
    config: DataConfig,
    folder: Path,
    *,
    input_size: int,
    workers: int = 1,
    engine: Engine | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Samples:
    """Render every chunk of ``config`` (as tasks of ``engine``) and load them all.

    The chunks are independent and each is deterministic from the config and its index, so the
    samples are the same whatever runs them (tested against the sequential engine).

    Parameters
    ----------
    config : DataConfig
    folder : Path
        Cache folder of the chunk files (on storage every worker reaches, for Ray).
    input_size : int
        Side of the crops, px.
    workers : int
        Without ``engine``: processes rendering chunks in parallel (a local pool; 1: in this
        process).
    engine : Engine, optional
        Where the chunks are rendered (:mod:`handctl.parallel.engine`, e.g. Ray); the caller
        closes it.
    progress : callable, optional
        ``progress(done_chunks, total_chunks)``.

    Raises
    ------
    HandctlError
        A chunk could not be rendered or written (its message says which).
    """
    n_chunks = -(-config.n_takes // config.takes_per_chunk)
    jobs = [(config, k, folder, input_size) for k in range(n_chunks)]
    own = engine is None
    if engine is None:
        parallel = workers > 1 and n_chunks > 1
        engine = make_engine("local" if parallel else "sequential", workers=min(workers, n_chunks))
    paths: dict[int, Path] = {}
    try:
        for outcome in engine.map(_build_chunk_args, jobs):
            if outcome.traceback is not None:  # a bug: keep where it happened
                raise RuntimeError(
                    f"rendering chunk {outcome.index} failed: {outcome.error}\n{outcome.traceback}"
                )
            if not outcome.ok:
                raise HandctlError(f"rendering chunk {outcome.index}: {outcome.error}")
            paths[outcome.index] = outcome.value
            if progress:
                progress(len(paths), n_chunks)
    finally:
        if own:
            engine.close()
    return Samples.concat([Samples.load(paths[k]) for k in range(n_chunks)])

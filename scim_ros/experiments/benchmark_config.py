"""What a run of the comparison study is: its scenes, its settings (the cache key) and its method names.

Why one module: the settings change the numbers, so they live in one dataclass (:class:`BenchConfig`,
whose defaults are the ones that run, taken from the trainer's and discovery's own configs) that is
stored in ``results.json`` and in each finished scene's cache key; ``scim benchmark`` and the bench
scripts build it through :func:`configure` (the ``--quick`` preset, sizes, checks).

Scenes: the settings beyond the paper (``select_tolerance``, the uncertain-cluster rule, heads-only
fine-tuning, distillation) were chosen on :data:`TUNING_SCENES`; the default scenes
(:data:`DEFAULT_SCENES`) are held out from that choice: evaluation seeds 10..18, television, books and
towel in turn. :func:`select_scenes` reads ``--scenes`` (a list, ``tuning``, ``held-out`` or
``random:N[:SEED]``) and refuses a list that mixes tuning and held-out seeds unless told otherwise.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from scim_ros.adaptation import pretrain
from scim_ros.adaptation.training import TrainConfig
from scim_ros.data import classes
from scim_ros.discovery import descriptors as ds
from scim_ros.discovery.pipeline import DiscoveryConfig
from scim_ros.errors import BenchmarkError
from scim_ros.mapping.config import DEFAULTS as MAP_DEFAULTS
from scim_ros.perception import segmentation as seg

NAMES_SHORT = {"segmentation": "seg", "geometric": "geom", "visual": "visual", "dino": "dino", "imagenet": "imgn"}
BASE_DESCRIPTORS = ("segmentation", "geometric", "visual")
# the scenes the settings beyond the paper were chosen on (their figures flatter those settings)
TUNING_SCENES = "0:television,1:books,2:towel"
# the held-out evaluation scenes: seeds 10..18, the three novel classes in turn (3 scenes each)
DEFAULT_SCENES = ("10:television,11:books,12:towel,13:television,14:books,15:towel,"
                  "16:television,17:books,18:towel")
QUICK_SCENES = "10:television,11:books,12:towel"   # --quick: the first held-out scene of each class
EVALUATION_SEEDS = range(100)                       # seeds of rooms the base model never saw
DEFAULT_DISCOVERY_SEEDS = (0, 1, 2)
QUICK_DISCOVERY_SEEDS = (0,)

# method names of Table 1 (row order)
M_BASE = "base model"
M_NAK_GEOM = "adapted Nakajima: seg + geom"
M_NAK_SEG = "adapted Nakajima: seg only"
M_UHL = "adapted Uhlemeyer"
M_UHL_MAP = "adapted Uhlemeyer + map"
M_SCIM = "SCIM (all descriptors)"
M_SCIM_NOFM = "SCIM without foundation features"
M_SCIM_UNC = "SCIM + uncertain-cluster rule (beyond the paper)"
BASELINES = (M_NAK_GEOM, M_NAK_SEG, M_UHL, M_UHL_MAP)
METHODS = (M_BASE, M_NAK_GEOM, M_NAK_SEG, M_UHL, M_UHL_MAP, M_SCIM, M_SCIM_NOFM, M_SCIM_UNC)   # Table 1 order
METHOD_SLUGS = {M_NAK_GEOM: "nakajima_seg_geom", M_NAK_SEG: "nakajima_seg", M_UHL: "uhlemeyer",
                M_UHL_MAP: "uhlemeyer_map", M_SCIM: "scim", M_SCIM_NOFM: "scim_no_foundation",
                M_SCIM_UNC: "scim_uncertain_rule"}
UNC_SUFFIX = " + uncertain-cluster rule"   # ablation line of the variant: "pseudo-labels: <SCIM set>" + this
DEFAULT_KEEP_UNCERTAIN = 0.6
QUICK_ABLATION = "segmentation;segmentation,geometric,visual"


@dataclass(frozen=True)
class SceneSpec:
    """One benchmark scene: a synthetic room (``seed``) with one novel object (NYU40 id ``novel``)."""

    seed: int
    novel: int

    @property
    def name(self) -> str:
        return f"synth_{self.seed}_{classes.class_name(self.novel).replace(' ', '_')}"


def parse_scenes(text: str) -> list[SceneSpec]:
    """``"0:25,1:books,2:towel"`` -> scene specs (novel by NYU40 id or name)."""
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        seed_s, sep, novel_s = part.partition(":")
        if not sep:
            raise BenchmarkError(f"--scenes entry {part!r} must be SEED:NOVEL (e.g. 0:television or 0:25)")
        try:
            seed = int(seed_s)
        except ValueError:
            raise BenchmarkError(f"--scenes entry {part!r}: seed {seed_s!r} is not an integer") from None
        try:
            novel = int(novel_s) if novel_s.strip().isdigit() else classes.nyu40_id(novel_s.strip())
        except KeyError as e:
            raise BenchmarkError(f"--scenes entry {part!r}: {e}") from None
        if novel not in classes.NOVEL_CLASS_IDS:
            raise BenchmarkError(f"--scenes entry {part!r}: novel class {novel} is not one of the outlier classes "
                                 f"{classes.NOVEL_CLASS_IDS} (television, books, towel)")
        if seed not in EVALUATION_SEEDS:
            raise BenchmarkError(f"--scenes entry {part!r}: evaluation seeds are 0..99 (others are pretraining "
                                 f"or validation scenes the base model may have seen)")
        if SceneSpec(seed, novel) in out:
            raise BenchmarkError(f"--scenes entry {part!r}: the scene {SceneSpec(seed, novel).name} is listed twice")
        out.append(SceneSpec(seed, novel))
    if not out:
        raise BenchmarkError("--scenes is empty")
    return out


TUNING_SEEDS = frozenset(s.seed for s in parse_scenes(TUNING_SCENES))


def is_tuning(seed: int) -> bool:
    """Whether scene seed ``seed`` is one the settings beyond the paper were tuned on."""
    return int(seed) in TUNING_SEEDS


def scene_names(text: str) -> list[str]:
    """The scene names of a ``SEED:NOVEL`` list (``synth_0_television``, ...)."""
    return [s.name for s in parse_scenes(text)]


def _draw_key(seed: int, what: str) -> str:
    return hashlib.sha256(f"scim-benchmark:{seed}:{what}".encode()).hexdigest()


def random_scenes(n: int, seed: int = 0) -> list[SceneSpec]:
    """``n`` held-out scenes drawn at random (never a tuning seed), the same for the same ``seed``.

    Rooms: the first ``n`` evaluation seeds (0..99 without the tuning seeds) in an order hashed from
    ``seed``; novel classes: television, books and towel in turn, in an order hashed from ``seed``, so
    each class gets ``n // 3`` scenes (one more for the first ``n % 3`` classes of that order). Sorted by
    room seed. The draw hashes with SHA-256, so it does not depend on the numpy or Python version.
    """
    pool = [s for s in EVALUATION_SEEDS if not is_tuning(s)]
    if not 1 <= n <= len(pool):
        raise BenchmarkError(f"--scenes random:{n}: draw 1..{len(pool)} scenes (the evaluation seeds 0..99 "
                             f"without the tuning seeds {sorted(TUNING_SEEDS)})")
    rooms = sorted(pool, key=lambda s: _draw_key(seed, f"room:{s}"))[:n]
    novel = sorted(classes.NOVEL_CLASS_IDS, key=lambda c: _draw_key(seed, f"class:{c}"))
    return sorted((SceneSpec(r, novel[i % len(novel)]) for i, r in enumerate(rooms)), key=lambda s: s.seed)


def select_scenes(text: str | None, *, quick: bool = False, allow_tuning: bool = False) -> list[SceneSpec]:
    """The scenes ``--scenes`` asks for.

    ``None``: :data:`DEFAULT_SCENES` (``quick``: :data:`QUICK_SCENES`); ``tuning``: :data:`TUNING_SCENES`;
    ``held-out``: :data:`DEFAULT_SCENES`; ``random:N[:SEED]``: :func:`random_scenes` (SEED 0 when left
    out); else a ``SEED:NOVEL`` list (:func:`parse_scenes`), which may not mix tuning and held-out seeds
    unless ``allow_tuning`` (the report keeps the two apart either way).
    """
    word = (text or "").strip()
    if not word:
        return parse_scenes(QUICK_SCENES if quick else DEFAULT_SCENES)
    if word == "tuning":
        return parse_scenes(TUNING_SCENES)
    if word == "held-out":
        return parse_scenes(DEFAULT_SCENES)
    if word.startswith("random:"):
        parts = word.split(":")[1:]
        try:
            if not 1 <= len(parts) <= 2:
                raise ValueError
            n, seed = int(parts[0]), int(parts[1]) if len(parts) == 2 else 0
        except ValueError:
            raise BenchmarkError(f"--scenes {word!r} must be random:N or random:N:SEED (integers)") from None
        return random_scenes(n, seed)
    specs = parse_scenes(word)
    tuning = [s.name for s in specs if is_tuning(s.seed)]
    held = [s.name for s in specs if not is_tuning(s.seed)]
    if tuning and held and not allow_tuning:
        raise BenchmarkError(
            f"--scenes mixes tuning scenes ({', '.join(tuning)}) with held-out scenes ({', '.join(held)}): the "
            f"settings beyond the paper were tuned on seeds {', '.join(map(str, sorted(TUNING_SEEDS)))} "
            f"({TUNING_SCENES}), so their figures flatter those settings. Drop them, run them alone "
            "(--scenes tuning), or pass --allow-tuning-scenes (the report keeps them out of the held-out "
            "averages and goals)")
    return specs


def parse_discovery_seeds(text: str | Sequence[int]) -> tuple[int, ...]:
    """``"0,1,2"`` (or ints) -> the discovery seeds, checked: non-negative integers, none twice."""
    parts = [p.strip() for p in text.split(",")] if isinstance(text, str) else list(text)
    try:
        seeds = tuple(int(p) for p in parts if p != "")
    except (TypeError, ValueError):
        raise BenchmarkError(f"--discovery-seeds {text!r} must be integers separated by commas, e.g. 0,1,2") from None
    if not seeds:
        raise BenchmarkError("--discovery-seeds is empty")
    if any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise BenchmarkError(f"--discovery-seeds {text!r}: each seed once, and >= 0")
    return seeds


def run_folder(scene: str, discovery_seed: int) -> str:
    """Folder of one scene and discovery seed, relative to the report (checkpoints, traces, pictures)."""
    return f"scenes/{scene}/seed_{int(discovery_seed)}"


def discovery_default(name: str) -> Any:
    """A default of :class:`DiscoveryConfig` (the graph's and ``scim discover``'s too)."""
    return getattr(DiscoveryConfig(), name)


def trainer_default(name: str) -> Any:
    """A default of the trainer's :class:`TrainConfig` (one place for the fine-tuning defaults)."""
    return getattr(TrainConfig(), name)


@dataclass
class BenchConfig:
    """Everything that changes the numbers (stored in results.json and in each scene's cache key).

    ``seed`` is the seed of one run of a scene (sampling, optimisation and training): the benchmark runs
    each scene once per ``discovery_seeds`` entry with ``seed`` set to it (:meth:`for_seed`), and each such
    run has its own cache key (``discovery_seeds`` is not part of it). The defaults are the default
    benchmark's settings. Those the graph has too come from its settings: the
    fine-tuning ones (``epochs``, ``lr``, ``distill``, ``train_backbone``) from ``TrainConfig``, ``frame_step``,
    ``samples_per_frame``, ``min_novel_pixels`` and ``select_tolerance`` from ``DiscoveryConfig``, ``voxel_size``
    from ``MapConfig``; ``n_calls`` (100, the graph's 200) and the scene size are the benchmark's own.
    """

    frames: int = 60
    width: int = 320
    height: int = 240
    n_calls: int = 100
    epochs: int = field(default_factory=lambda: trainer_default("epochs"))
    seed: int = DEFAULT_DISCOVERY_SEEDS[0]
    discovery_seeds: tuple[int, ...] = DEFAULT_DISCOVERY_SEEDS
    frame_step: int = field(default_factory=lambda: discovery_default("frame_step"))
    samples_per_frame: int = field(default_factory=lambda: discovery_default("samples_per_frame"))
    nakajima_calls: int = 50
    nakajima_frame_step: int = 20
    voxel_size: float = MAP_DEFAULTS.voxel_size
    lr: float = field(default_factory=lambda: trainer_default("lr"))
    batch_size: int = 8
    # beyond the paper: the trainer's distillation weight on unlabelled pixels (0 = the paper's fine-tuning)
    distill: float = field(default_factory=lambda: trainer_default("distill"))
    # beyond the paper: the trainer's choice of fine-tuning the backbone too (False = the heads only)
    train_backbone: bool = field(default_factory=lambda: trainer_default("train_backbone"))
    threads: int = 2
    ablation: tuple[tuple[str, ...], ...] = (("segmentation",), ("segmentation", "geometric"),
                                             ("segmentation", "visual"), BASE_DESCRIPTORS)
    foundation: tuple[str, ...] = ()
    dino_weights: str | None = None
    imagenet_weights: str | None = None
    resnet_arch: str = "resnet101"
    min_novel_pixels: int = field(default_factory=lambda: discovery_default("min_novel_pixels"))
    opt_points: int = 40             # traced calls re-evaluated for the optimisation figure
    # beyond the paper: share of uncertain pixels from which a SCIM cluster never merges (0 = no such row)
    keep_uncertain_novel: float = DEFAULT_KEEP_UNCERTAIN
    # beyond the paper: SCIM keeps the fewest-clusters call within this of the best objective (0 = argmax)
    select_tolerance: float = field(default_factory=lambda: discovery_default("select_tolerance"))
    model: str = ""
    model_digest: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def scim_descriptors(self) -> tuple[str, ...]:
        return BASE_DESCRIPTORS + tuple(self.foundation)

    def variants(self) -> list[tuple[str, ...]]:
        """Descriptor sets to run: the ablation plus SCIM's (with and without foundation features)."""
        out: list[tuple[str, ...]] = []
        for v in [*self.ablation, BASE_DESCRIPTORS, self.scim_descriptors]:
            if tuple(v) not in out:
                out.append(tuple(v))
        return out

    def for_seed(self, seed: int) -> BenchConfig:
        """The configuration of the run with discovery seed ``seed`` (its ``key`` is that run's cache key)."""
        return replace(self, seed=int(seed), discovery_seeds=(int(seed),))

    def key(self) -> str:
        d = asdict(self)
        d.pop("threads")
        d.pop("opt_points")
        d.pop("discovery_seeds")
        if not d["keep_uncertain_novel"]:   # variant off: the key of a configuration without it (old caches)
            d.pop("keep_uncertain_novel")
        return hashlib.sha1(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def configure(scenes: str | None = None, *, quick: bool = False, frames: int | None = None, size: str | None = None,
              n_calls: int | None = None, nakajima_calls: int | None = None, epochs: int | None = None,
              distill: float | None = None, train_backbone: bool = False, lr: float | None = None,
              dino: str | None = None, imagenet: str | None = None, resnet_arch: str | None = None,
              ablation: str | None = None, keep_uncertain_novel: float | None = None,
              select_tolerance: float | None = None, discovery_seeds: str | Sequence[int] | None = None,
              threads: int | None = None, allow_tuning_scenes: bool = False
              ) -> tuple[BenchConfig, list[SceneSpec]]:
    """A checked configuration and its scenes; ``None`` = :class:`BenchConfig`'s default (or the quick preset's).

    ``scenes``: see :func:`select_scenes`. ``quick``: the smoke-test preset (16 frames at 160x120, 8 + 6
    optimisation calls, 1 epoch, two ablation sets, :data:`QUICK_SCENES`, discovery seed 0). ``size`` is ``WxH``; ``ablation`` ``;``-separated sets of ``,``-separated descriptor
    names; ``dino`` / ``imagenet`` weight files add those descriptors to SCIM. The sampling step and the
    smallest novel class follow the frame count and size.
    """
    defaults = BenchConfig()
    size = size or ("160x120" if quick else f"{defaults.width}x{defaults.height}")
    try:
        width, height = (int(v) for v in size.lower().split("x"))
    except ValueError:
        raise BenchmarkError(f"--size {size!r} must be WxH, e.g. 320x240") from None
    if width < 32 or height < 32:
        raise BenchmarkError(f"--size {size!r}: frames must be at least 32x32")
    frames = frames if frames is not None else (16 if quick else defaults.frames)
    if frames < 8:
        raise BenchmarkError(f"--frames {frames}: need at least 8 frames per trajectory")
    ablation_text = ablation or (QUICK_ABLATION if quick else None)
    kw: dict[str, Any] = {}
    if ablation_text:
        sets = tuple(tuple(n.strip() for n in s.split(",") if n.strip()) for s in ablation_text.split(";") if s.strip())
        for s in sets:
            ds.check_names(s)
        kw["ablation"] = sets
    foundation = tuple(n for n, w in (("dino", dino), ("imagenet", imagenet)) if w)
    for flag, w in (("--dino", dino), ("--imagenet", imagenet)):
        if w and not Path(w).is_file():
            raise BenchmarkError(f"{flag} {w}: no such weights file")
    given = {"n_calls": n_calls if n_calls is not None else (8 if quick else None),
             "nakajima_calls": nakajima_calls if nakajima_calls is not None else (6 if quick else None),
             "epochs": epochs if epochs is not None else (1 if quick else None),
             "opt_points": 10 if quick else None, "distill": distill, "lr": lr, "threads": threads,
             "resnet_arch": resnet_arch, "train_backbone": True if train_backbone else None,
             "keep_uncertain_novel": None if keep_uncertain_novel is None else float(keep_uncertain_novel),
             "select_tolerance": None if select_tolerance is None else float(select_tolerance)}
    kw.update({k: v for k, v in given.items() if v is not None})
    seeds = parse_discovery_seeds(discovery_seeds if discovery_seeds is not None
                                  else QUICK_DISCOVERY_SEEDS if quick else defaults.discovery_seeds)
    kw.update(seed=seeds[0], discovery_seeds=seeds)
    cfg = BenchConfig(
        frames=frames, width=width, height=height, foundation=foundation, dino_weights=dino, imagenet_weights=imagenet,
        frame_step=5 if frames >= 40 else 4, min_novel_pixels=1000 if width * height >= 320 * 240 else 250, **kw)
    if cfg.select_tolerance < 0:
        raise BenchmarkError(f"--select-tolerance {cfg.select_tolerance:g} must be >= 0")
    if not 0.0 <= cfg.keep_uncertain_novel <= 1.0:
        raise BenchmarkError(f"--keep-uncertain-novel {cfg.keep_uncertain_novel:g}: a share in 0..1 (0 = off)")
    if not cfg.distill >= 0:
        raise BenchmarkError(f"--distill {cfg.distill:g} must be >= 0 (0 = off)")
    if cfg.n_calls < 1 or cfg.nakajima_calls < 1 or cfg.epochs < 1:
        raise BenchmarkError("--n-calls, --nakajima-calls and --epochs must be >= 1")
    return cfg, select_scenes(scenes, quick=quick, allow_tuning=allow_tuning_scenes)


def variant_label(names: Sequence[str]) -> str:
    """A descriptor set in the report's words (``seg + geom + visual``)."""
    return " + ".join(NAMES_SHORT.get(n, n) for n in names)


def variant_slug(names: Sequence[str]) -> str:
    """A descriptor set as a folder name (``seg_geom_visual``)."""
    return "_".join(NAMES_SHORT.get(n, n) for n in names)


def resolve_model(model: str | None) -> Path:
    """The base checkpoint: a path, a pretraining config name, or ``default`` / None (``$SCIM_MODEL``, else shipped)."""
    name = model or "default"
    if name == "default":   # $SCIM_MODEL, else the shipped model
        return seg.default_checkpoint_path()
    if name in pretrain.CONFIGS:
        return pretrain.cached_base_model(name, progress=True)
    p = Path(name)
    if not p.is_file():
        raise BenchmarkError(f"--model {name}: no such checkpoint (or pretraining config: {sorted(pretrain.CONFIGS)})")
    return p


def model_digest(path: Path) -> str:
    """Size and modification time of a checkpoint: part of the cache key, cheaper than a hash."""
    st = path.stat()
    return f"{st.st_size}-{int(st.st_mtime)}"

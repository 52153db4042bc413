"""The package's exceptions, in one place: every error names the input and what is wrong with it.

All derive from :class:`ScimError`, so a caller can catch the package's own errors apart from bugs.
"""

from __future__ import annotations

from pathlib import Path


class ScimError(Exception):
    """Base of every error scim_ros raises on bad input or a failed step."""


class SettingsError(ScimError, ValueError):
    """A setting (node parameter, CLI option, config value) is unknown or has the wrong type."""


# --- adaptation
class TrainingError(ScimError, ValueError):
    """Training inputs are unusable: empty / mismatched data, incompatible checkpoint or state."""


# --- data
class BagError(ScimError, ValueError):
    """A bag cannot be read or written; the message names the bag and what is wrong."""


class IncompleteBagError(BagError):
    """The bag is an interrupted recording (``<name>.partial``); see :func:`scim_ros.data.bag.recover`."""


class BagExistsError(BagError):
    """The target bag exists and ``force`` was not given."""


class ConversionError(ScimError, ValueError):
    """A message cannot be converted: wrong encoding, size, step or an invalid pose."""


class SceneError(ScimError, ValueError):
    """A scene file or folder is missing, malformed or inconsistent (the message names it)."""


class TruncatedSensError(SceneError):
    """A ``.sens`` file ends inside a frame; ``frame`` is the first broken one (0-based)."""

    def __init__(self, path: Path, frame: int, num_frames: int, detail: str):
        self.path, self.frame, self.num_frames = Path(path), frame, num_frames
        super().__init__(
            f"{path}: truncated .sens file, frame {frame} of {num_frames} is incomplete ({detail}); "
            f"frames 0..{frame - 1} are intact (Scene.open(..., allow_truncated=True) reads them)"
        )


# --- discovery
class DescriptorError(ScimError, ValueError):
    """A descriptor cannot be computed (unknown name, missing input, non-finite values, bad weights)."""


class ClusteringInputError(ScimError, ValueError):
    """Bad input to the clustering stage (names the input and what is wrong)."""


class DiscoveryError(ScimError, ValueError):
    """Discovery cannot run on this input (no records, too few samples, missing delta, ...)."""


class PseudoLabelError(ScimError, ValueError):
    """Inputs to pseudo-label compilation are inconsistent (shapes, ids)."""


class SamplingError(ScimError, ValueError):
    """The records cannot be subsampled (no frames, inconsistent shapes, ...)."""


# --- evaluation
class BaselineError(ScimError, ValueError):
    """Inputs to a baseline are inconsistent (shapes, empty data, bad parameters)."""


class EvaluationError(ScimError, ValueError):
    """Inputs to the evaluation are inconsistent (shapes, id ranges)."""


class EvaluateError(ScimError, ValueError):
    """Bad inputs to an evaluation (missing GT, unmatched sizes, unknown topics)."""


# --- experiments
class BenchmarkError(ScimError, ValueError):
    """Bad benchmark arguments (scene list, sizes, weights)."""


class DemoError(ScimError, RuntimeError):
    """The demo cannot go on (a missing or damaged checkpoint, a failed node graph); ``exit_code`` for the CLI."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


# --- mapping
class MapError(ScimError):
    """Base class of the mapping errors."""


class MapInputError(MapError, ValueError):
    """An input frame (or a render request) is malformed; the map was not touched."""


class NoValidDepthError(MapInputError):
    """A frame without one valid depth pixel (all 0, non-finite or out of range); the map was not touched."""


class MapFullError(MapError, RuntimeError):
    """The frame needs more voxel blocks than ``block_count`` allows; the map was not touched."""


# --- perception
class ManifestError(ScimError, ValueError):
    """A checkpoint whose bytes do not match its manifest (damaged, truncated or replaced)."""


class CheckpointError(ScimError, ValueError):
    """A checkpoint file that cannot be used (unreadable, bad meta, keys/shapes mismatch)."""


# --- synth
class SynthError(ScimError, ValueError):
    """Synthetic scene arguments out of range (sizes, frame counts, trajectories) or unknown novel classes."""


# --- ros
class LaunchError(ScimError, ValueError):
    """The launch config is invalid (names the file and the entry)."""


class ShutdownRequested(ScimError):
    """The node process is stopping (SIGINT / SIGTERM / launch shutdown): a long step ends early, publishing nothing."""

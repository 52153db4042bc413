"""The settings of each node, declared once (name, default, description) and read by the nodes, the
launcher's override check and ``docs/parameters.md``.

A node's parameters are the settings of the dataclasses :data:`NODES` lists for it: its own (below) and those
of the step it runs (``DiscoveryConfig``, ``TrainConfig``). This module imports no ROS.
"""

from __future__ import annotations

from dataclasses import dataclass

from scim_ros.adaptation.training import TrainConfig
from scim_ros.discovery.pipeline import DiscoveryConfig
from scim_ros.errors import SettingsError
from scim_ros.mapping.config import MapConfig
from scim_ros.ros.poses import PoseSettings
from scim_ros.ros.qos import QosSettings
from scim_ros.settings import Setting, markdown_table, setting, settings_of


@dataclass
class PlayerSettings:
    """The bag player: what it plays, how it paces frames and how it ends."""

    bag: str = setting('', 'rosbag2 folder to play', read_only=True)
    topics: list[str] = setting([], 'topics to publish (empty: all topics of the bag)')
    mode: str = setting('lossless', "'lossless' (paced by wait_for_topics) or 'realtime' (bag time x rate)")
    rate: float = setting(1.0, 'realtime mode: playback speed factor')
    frame_topic: str = setting('/camera/color/image_raw', 'topic whose messages define frames')
    require_topics: list[str] = setting(["/camera/color/image_raw", "/camera/depth/image_raw",
                                         "/camera/color/camera_info", "/camera/pose"],
                                        "topics the bag must hold, with messages, before the first frame is sent "
                                        "(the graph's camera inputs; empty = no check)")
    wait_for_topics: list[str] = setting([], "lossless mode: outputs ('name' or 'name:pkg/msg/Type') whose header stamps acknowledge a frame; empty = no pacing (as fast as possible)")
    max_in_flight: int = setting(2, 'lossless mode: frames published but not yet acknowledged')
    frame_timeout_s: float = setting(30.0, 'lossless mode: release (and count) a frame not acknowledged in time')
    qos_depth: int = setting(100, 'publisher history depth (reliable, volatile)')
    publish_clock: bool = setting(True, 'publish rosgraph_msgs/Clock with the bag time')
    wait_for_subscribers: int = setting(1, 'wait until the frame topic has this many subscribers before starting')
    subscribers_on_all_topics: bool = setting(False, 'wait until every played topic (not only the frame topic) has wait_for_subscribers subscribers, e.g. for a recorder of all of them')
    startup_timeout_s: float = setting(20.0, 'how long to wait for subscribers / acknowledging publishers')
    start_delay_s: float = setting(0.2, 'extra settling time before the first message')
    delivery_timeout_s: float = setting(10.0, 'after the first frame (lossless mode) and at the end, wait up to this long until every reliable subscriber acknowledged every message (0 = no wait)')
    max_frames: int = setting(0, 'stop after this many frames (0: whole bag)')
    call_finalize: bool = setting(False, 'call the finalize service (std_srvs/Trigger) after the last frame')
    finalize_service: str = setting('/scim/finalize', 'finalize service name')
    finalize_timeout_s: float = setting(600.0, 'how long to wait for the finalize response')
    done_topic: str = setting('/scim/player/done', 'std_msgs/Bool (transient-local) set True at the end')
    status_topic: str = setting('/scim/status', 'std_msgs/String JSON progress and the done event')
    status_period_s: float = setting(1.0, 'progress report period')
    exit_on_done: bool = setting(True, 'exit after the end of the bag (else keep the node alive)')
    done_linger_s: float = setting(1.0, 'time the done message is served before exiting')


@dataclass
class RecorderSettings:
    """The bag recorder: what it records, how it stores it and when it stops."""

    bag: str = setting('', 'rosbag2 folder to create', read_only=True)
    storage: str = setting('mcap', "'mcap' or 'sqlite3'")
    topics: list[str] = setting([], "topics to record: 'name' (type from the graph) or 'name:pkg/msg/Type'")
    all_topics: bool = setting(False, "record every topic discovered (except ROS internals) when 'topics' is empty")
    force: bool = setting(False, 'replace an existing bag (only once the new one is complete)')
    qos_depth: int = setting(100, 'subscription history depth (reliable)')
    queue_size: int = setting(500, 'bounded queue between subscriptions and the writer')
    queue_block_s: float = setting(0.5, 'how long a full queue may block a callback before the message is dropped')
    flush_period_s: float = setting(1.0, 'make recorded messages durable at this period')
    timestamp: str = setting('header', "'header' (header stamp where the type has one) or 'receive' (node clock)")
    discovery_period_s: float = setting(0.5, 'how often to look for topics whose type is not known yet')
    stop_on_topic: str = setting('/scim/player/done', "stop after True (Bool) / a 'done' JSON state (String) here; '' = off")
    stop_on_type: str = setting('std_msgs/msg/Bool', 'type of stop_on_topic: std_msgs/msg/Bool or std_msgs/msg/String')
    stop_delay_s: float = setting(1.0, 'keep recording this long after a stop condition (trailing outputs)')
    stop_after: list[str] = setting([], "stop after N messages on a topic: 'topic:N' entries")
    max_duration_s: float = setting(0.0, 'stop after this long (0: no limit)')
    status_topic: str = setting('/scim/status', 'std_msgs/String JSON progress')
    status_period_s: float = setting(2.0, 'progress report period')


@dataclass
class SegmentationNodeSettings:
    """The segmentation node: the model it runs and how it queues frames."""

    model_path: str = setting('', 'segmentation checkpoint (.pt); empty = perception.segmentation.default_checkpoint_path() ($SCIM_MODEL, else the base model shipped in the package)', read_only=True)
    device: str = setting('cpu', "torch device of the network ('cpu', 'cuda', 'cuda:0')")
    threads: int = setting(2, "torch intra-op threads (0 = torch's default)")
    queue_size: int = setting(2, 'colour frames waiting for inference; a full queue drops its oldest frame (counted)')
    batch_size: int = setting(1, 'frames per inference call (the worker takes up to this many queued frames)')
    feature_every: int = setting(5, 'publish /scim/semantics/features for every k-th processed frame (0 = never)')
    uncertainty: str = setting('', "uncertainty method override ('sml', 'maxlogit', 'entropy'); empty = the checkpoint's")
    status_period_s: float = setting(2.0, 'seconds between /scim/status messages')


@dataclass
class MappingNodeSettings:
    """The mapping node's own settings: frame synchronisation and its outputs (the map's are MapConfig's)."""

    integrate_color: bool = setting(False, 'also synchronise /camera/color/image_raw and integrate colour')
    sync_timeout_s: float = setting(10.0, 'seconds (wall clock) a frame waits for its other parts before it is dropped')
    sync_max_pending: int = setting(60, 'most frames waiting for their other parts (oldest dropped first)')
    camera_info_sync: str = setting('exact', "'exact': camera info of the same stamp; 'latest': the latest camera info")
    integrate_queue: int = setting(30, 'synchronised frames waiting for integration (oldest dropped first)')
    publish_period_s: float = setting(1.0, 'seconds between checks for a changed map to publish on /scim/map/voxels (latched): it goes out while somebody subscribes, else once it did not change for a period (0 = only at /scim/finalize)')
    voxels_weight_threshold: float = setting(1.0, 'TSDF weight a voxel needs to be published')
    voxels_max_duty: float = setting(0.1, 'most share of the time spent on /scim/map/voxels (the extraction takes CPU from integration): after a message that took t s the next waits at least t * (1 / duty - 1) s, whatever publish_period_s says; 1 = no limit')
    map_path: str = setting('', 'file of the save / load services (.npz); empty = the services answer failure', read_only=True)
    frame_id: str = setting('map', 'frame of /scim/map/voxels')
    status_period_s: float = setting(2.0, 'seconds between /scim/status messages')


@dataclass
class RenderingNodeSettings:
    """The rendering node: standalone map loading and its render publishers."""

    map_path: str = setting('', 'standalone only: saved map to load at start (.npz from /scim/map/save)', read_only=True)
    map_device: str = setting('CPU:0', 'standalone only: Open3D device of the loaded map')
    render_requests: bool = setting(False, 'render every PoseStamped on /scim/render/request (K from camera info)')
    publish_depth: int = setting(100, 'history depth of the render publishers (reliable)')
    ack_timeout_s: float = setting(2.0, 'after every ack_every published renderings (and at the end of a burst) wait up to this long for subscribers to acknowledge them (paces bursts so no reliable subscriber loses one; 0 = no wait)')
    ack_every: int = setting(10, 'renderings published between two waits for acknowledgements (within publish_depth: a reliable subscriber never has more outstanding)')


@dataclass
class DiscoveryNodeSettings:
    """The discovery node's own settings (the method's are DiscoveryConfig's)."""

    model_path: str = setting('', 'checkpoint for features of frames that came without them, and its delta; empty = perception.segmentation.default_checkpoint_path()', read_only=True)
    device: str = setting('cpu', 'torch device of that model')
    threads: int = setting(2, "torch threads (0 = torch's default)")
    delta: str = setting('checkpoint', "confidence threshold on the rendered uncertainty: 'checkpoint' (the checkpoint's calibrated meta['uncertainty']['delta']), 'percentile' (its meta['uncertainty']['percentile_delta']) or a number, e.g. '-5.5'")
    max_frames: int = setting(5000, 'frames kept for the finalize step; beyond it the trajectory is thinned '
                                    'evenly (every other kept frame goes, counted as frame_buffer_thinned)')
    max_frame_mb: float = setting(1024.0, 'memory the kept frames (colour, labels, features) may take, in MiB; '
                                          'beyond it the trajectory is thinned evenly as for max_frames. 320x240 '
                                          'with features of every frame takes about 0.8 MiB a frame, 640x480 '
                                          'about 3.3 MiB')
    out_dir: str = setting('', 'write trace.csv, trace.png and discovery.json of each run here (empty = nowhere)', read_only=True)
    drain_timeout_s: float = setting(60.0, 'finalize first waits this long for the mapping node to integrate queued frames')
    publish_clusters: bool = setting(True, 'also publish /scim/clusters')
    ack_timeout_s: float = setting(2.0, 'after every ack_every published result images (and before the classes table) wait up to this long for subscribers to acknowledge them (so a reliable recorder loses none; 0 = no wait)')
    ack_every: int = setting(10, 'result images published between two waits for acknowledgements (each wait is a round trip; the publishers keep 100)')


@dataclass
class TrainerNodeSettings:
    """The trainer node's own settings (fine-tuning itself is TrainConfig's)."""

    bag: str = setting('', 'recorded rosbag2 with /scim/pseudolabels and /camera/color/image_raw (required)', read_only=True)
    base_model: str = setting('', 'checkpoint to extend; empty = perception.segmentation.default_checkpoint_path()', read_only=True)
    out: str = setting('', 'adapted checkpoint to write (.pt, required)', read_only=True)
    classes_file: str = setting('', "class table JSON when the bag has no /scim/pseudolabels/classes (empty = the bag's)", read_only=True)
    max_frames: int = setting(0, 'use at most this many frames of the bag (0 = all)')
    resume: bool = setting(False, 'continue from <out>.state when it exists')


NODES: dict[str, tuple[type, ...]] = {
    "player": (PlayerSettings,),
    "recorder": (RecorderSettings,),
    "segmentation": (SegmentationNodeSettings, QosSettings),
    "mapping": (MapConfig, MappingNodeSettings, PoseSettings, QosSettings),
    "rendering": (RenderingNodeSettings, QosSettings),
    "discovery": (DiscoveryNodeSettings, DiscoveryConfig, QosSettings),
    "trainer": (TrainerNodeSettings, TrainConfig),
}


def node_settings(node: str) -> list[Setting]:
    """Every parameter of a node, in declaration order; a name declared twice is an error."""
    if node not in NODES:
        raise SettingsError(f"no node {node!r}; nodes: {sorted(NODES)}")
    out: list[Setting] = []
    seen: dict[str, str] = {}
    for cls in NODES[node]:
        for s in settings_of(cls):
            if s.name in seen:
                raise SettingsError(f"node {node!r}: setting {s.name!r} is declared by {seen[s.name]} and {s.owner}")
            seen[s.name] = s.owner
            out.append(s)
    return out


PARAMETERS_DOC = "docs/parameters.md"


def parameters_markdown() -> str:
    """``docs/parameters.md``: every node's parameters with default and description, made from the settings."""
    parts = ["# Parameters", "",
             "Generated from the settings dataclasses (`scim_ros/ros/settings.py` lists which a node declares) by "
             "`python tools/gen_parameters.py`; a test checks that this file is current. The launch configs in "
             "`scim_ros/config/` and `-p NODE.PARAM=VALUE` override these defaults; `scim discover` and `scim train` take "
             "the same settings of `DiscoveryConfig` and `TrainConfig` as options (`--name-with-dashes`).", ""]
    for node, classes in NODES.items():
        owners = ", ".join(f"`{c.__module__}.{c.__name__}`" for c in classes)
        parts += [f"## {node}", "", f"Declared from {owners}.", "", markdown_table(node_settings(node)), ""]
    return "\n".join(parts)

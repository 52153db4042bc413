"""Bad input to the verbs: a one-line error naming the input and what is wrong (exit 1, no traceback), or a
counted, reported drop, and never a partial output that looks complete."""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from builders import camera_bag, scene_frames, tiny_checkpoint

from scim_ros.cli.main import main as scim

# a discovery run that is plumbing only: a random network, everything confident
DISCOVER = ["--delta", "1e9", "--n-calls", "4", "--frame-step", "1", "--samples-per-frame", "40", "--voxel-size",
            "0.05", "--threads", "1", "--keep-features", "all", "--descriptors", "segmentation", "--quiet"]
ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def run(argv: list[str]) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``scim ARGV``; a traceback would fail the test."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = scim(argv)
    return rc, out.getvalue(), err.getvalue()


def one_line_error(err: str, *needles: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])


DENIED = ("Permission denied", "Operation not permitted")


def denied(err: str) -> bool:
    return any(d in err for d in DENIED)


@pytest.fixture
def read_only():
    """Makes a folder read-only: chmod, or, for root (whom chmod does not stop), the immutable attribute where
    that can be set; skips when neither stops this user. Undone after the test."""
    undo: list[list[str]] = []

    def make(folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        folder.chmod(0o555)
        undo.append(["chmod", "755", str(folder)])
        if os.access(folder, os.W_OK):   # root: try chattr +i
            ok = shutil.which("chattr") and subprocess.run(["chattr", "+i", str(folder)],
                                                           capture_output=True).returncode == 0
            if ok:
                undo.insert(0, ["chattr", "-i", str(folder)])
            probe = folder / ".probe"
            try:
                probe.touch()
            except OSError:
                return folder
            probe.unlink()
            pytest.skip("this user (root) can write into a read-only folder")
        return folder

    yield make
    for cmd in undo:
        subprocess.run(cmd, capture_output=True)


# ------------------------------------------------------------------------------------------------
# scim discover on a bag with bad frames: one run shared by the tests of the cases
# ------------------------------------------------------------------------------------------------

N_FRAMES = 8
N_DUPLICATES = 3


@pytest.fixture(scope="module")
def bad_frames_run(tmp_path_factory):
    """A bag of 8 frames: frame 2 with all-zero depth, frame 4 with depth on odd rows only, frame 5 a 32FC1
    depth with NaN rows, frame 6 sent 3 more times with the same header stamp; discovered with --max-frames 0."""
    root = tmp_path_factory.mktemp("discover")
    frames = scene_frames(N_FRAMES)
    frames[2]["depth"] = np.zeros_like(frames[2]["depth"])
    frames[4]["depth"] = frames[4]["depth"].copy()
    frames[4]["depth"][0::2] = 0.0
    frames[5]["depth"] = frames[5]["depth"].copy()
    frames[5]["depth"][0::2] = np.nan
    frames[5]["depth_encoding"] = "32FC1"
    dup = frames[6]
    for k in range(N_DUPLICATES):  # later receive times, the same header stamp, other content
        frames.insert(7 + k, {**dup, "bag_ns": dup["stamp_ns"] + 1000 * (k + 1), "color": 255 - dup["color"]})
    bag = camera_bag(root / "bag", frames)
    ckpt = tiny_checkpoint(root / "tiny.pt")
    out = root / "out"
    rc, stdout, stderr = run(["discover", str(bag), "--model", str(ckpt), "-o", str(out), "--max-frames", "0",
                              *DISCOVER])
    return {"rc": rc, "stdout": stdout, "stderr": stderr, "out": out, "bag": bag, "ckpt": ckpt,
            "frames": frames, "root": root}


def summary(run_: dict) -> dict:
    assert run_["rc"] == 0, run_["stderr"]
    return json.loads(run_["stdout"].strip().splitlines()[-1])


@pytest.mark.slow
def test_discover_skips_and_counts_frames_without_valid_depth(bad_frames_run):
    s = summary(bad_frames_run)
    # the all-zero frame is skipped and counted; alternate rows and NaN rows are integrated, pixel by pixel
    assert s["skipped"]["no_valid_depth"] == 1
    assert s["frames"] == N_FRAMES - 1


@pytest.mark.slow
def test_discover_keeps_the_first_of_frames_with_one_stamp(bad_frames_run):
    s = summary(bad_frames_run)
    assert s["skipped"]["duplicate_stamp"] == N_DUPLICATES
    pngs = sorted((bad_frames_run["out"] / "pseudolabels").glob("*.png"))
    assert s["pngs"] == len(pngs) == s["frames"] == N_FRAMES - 1
    from scim_ros.data.bag import bag_info

    assert bag_info(bad_frames_run["out"] / "pseudolabels_bag").topics["/scim/pseudolabels"][1] == len(pngs)


@pytest.mark.slow
def test_discover_max_frames_0_is_all_frames_and_negative_is_refused(bad_frames_run, tmp_path):
    assert summary(bad_frames_run)["frames"] == N_FRAMES - 1   # --max-frames 0 ran on every frame
    rc, _, err = run(["discover", str(bad_frames_run["bag"]), "-o", str(tmp_path / "o"), "--max-frames", "-1",
                      *DISCOVER])
    assert rc == 1
    one_line_error(err, "--max-frames must be >= 0")


@pytest.mark.slow
def test_discover_full_disk_leaves_the_earlier_outputs(bad_frames_run, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(bad_frames_run["out"], out)
    before = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    from scim_ros.discovery import pipeline

    calls = {"n": 0}
    real = pipeline.atomic_save_png

    def save_png(path, array):  # the disk fills up after two pseudo-label PNGs
        calls["n"] += 1
        if calls["n"] > 2:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, array)

    monkeypatch.setattr(pipeline, "atomic_save_png", save_png)
    rc, _, err = run(["discover", str(bad_frames_run["bag"]), "--model", str(bad_frames_run["ckpt"]), "-o", str(out),
                      "--force", *DISCOVER])
    assert rc == 1
    one_line_error(err, f"cannot write {out}", "No space left on device")
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == before   # the earlier run's outputs, intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]                 # no temporary folder left


@pytest.mark.slow
def test_discover_no_bag_replaces_earlier_outputs_as_a_whole_only_with_force(bad_frames_run, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(bad_frames_run["out"], out)
    (out / "pseudolabels" / "123.png").write_bytes(b"stale")
    (out / "notes.txt").write_text("mine")
    argv = ["discover", str(bad_frames_run["bag"]), "--model", str(bad_frames_run["ckpt"]), "-o", str(out),
            "--no-bag", "--max-frames", "2", *DISCOVER]
    rc, _, err = run(argv)
    assert rc == 1
    one_line_error(err, str(out), "outputs of an earlier run", "pseudolabels_bag", "--force")
    assert (out / "pseudolabels" / "123.png").exists() and (out / "pseudolabels_bag").is_dir()
    rc, stdout, err = run([*argv, "--force"])
    assert rc == 0, err
    s = json.loads(stdout.strip().splitlines()[-1])
    assert not (out / "pseudolabels_bag").exists()                                # no old bag beside new PNGs
    assert len(list((out / "pseudolabels").iterdir())) == s["pngs"] == 2          # no stale PNG
    assert (out / "notes.txt").read_text() == "mine"                              # what is not an output stays
    assert s["pseudolabels_dir"] == str(out / "pseudolabels")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.slow
def test_discover_read_only_output_folder(bad_frames_run, tmp_path, read_only):
    parent = read_only(tmp_path / "ro")
    rc, _, err = run(["discover", str(bad_frames_run["bag"]), "--model", str(bad_frames_run["ckpt"]), "-o",
                      str(parent / "out"), *DISCOVER])
    assert rc == 1
    one_line_error(err, f"cannot write {parent / 'out'}")
    assert denied(err), err
    assert list(parent.iterdir()) == []


def test_discover_names_the_reason_when_no_frame_is_complete(tmp_path):
    rng = np.random.default_rng(0)
    frames = [{"stamp_ns": 10**9 + i, "color": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
               "depth": np.full((24, 32), 2.0, np.float32), "K": np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]),
               "pose": np.eye(4)} for i in range(3)]
    frames[0]["pose_raw"] = [0, 0, 0, float("nan"), 0, 0, 1]
    frames[1]["pose_raw"] = [0, 0, 0, 0, 0, 0, 2.0]       # not a unit quaternion
    frames[2]["K"] = np.zeros((3, 3))
    bag = camera_bag(tmp_path / "bag", frames)
    rc, _, err = run(["discover", str(bag), "--model", str(tiny_checkpoint(tmp_path / "m.pt")), "-o",
                      str(tmp_path / "out"), *DISCOVER])
    assert rc == 1
    one_line_error(err, str(bag), "no frames", "2 bad_pose (non-finite pose or non-unit quaternion)",
                   "1 bad_camera_info")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------
# scim convert
# ------------------------------------------------------------------------------------------------

def _export(tmp_path: Path, n: int = 4, K: np.ndarray | None = None) -> Path:
    from scim_ros.data.scene import Frame, write_export

    rng = np.random.default_rng(0)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]) if K is None else K
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[:3, 3] = [0.05 * i, 0.0, 1.0]
        frames.append(Frame(index=i, stamp_ns=i * 33_333_333, color=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                            depth=rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32), pose=T, K=K.copy(),
                            labels=rng.integers(0, 41, (48, 64)).astype(np.uint16)))
    return write_export(tmp_path / "scene", frames, K, identity_label_map=True)


def test_convert_read_only_output_folder(tmp_path, read_only):
    scene = _export(tmp_path)
    parent = read_only(tmp_path / "ro")
    rc, _, err = run(["convert", str(scene), "-o", str(parent / "bag")])
    assert rc == 1
    one_line_error(err, f"cannot write {parent / 'bag'}")
    assert denied(err), err
    assert list(parent.iterdir()) == []


def test_convert_full_disk(tmp_path, monkeypatch):
    from scim_ros.data import bag as bagio

    scene = _export(tmp_path)
    real = bagio.BagWriter.write_raw
    calls = {"n": 0}

    def write_raw(self, *a, **k):
        calls["n"] += 1
        if calls["n"] > 7:
            raise ENOSPC
        return real(self, *a, **k)

    monkeypatch.setattr(bagio.BagWriter, "write_raw", write_raw)
    rc, _, err = run(["convert", str(scene), "-o", str(tmp_path / "bags" / "b")])
    assert rc == 1
    one_line_error(err, f"cannot write {tmp_path / 'bags' / 'b'}", "No space left on device")
    assert list((tmp_path / "bags").iterdir()) == []


def test_convert_refuses_zero_intrinsics_and_counts_bad_frames(tmp_path):
    from scim_ros.data import bag as bagio
    from scim_ros.data.scene import Frame

    # the scene's intrinsics are zero: refused before a bag is written
    scene = _export(tmp_path, K=np.zeros((3, 3)))
    rc, _, err = run(["convert", str(scene), "-o", str(tmp_path / "b")])
    assert rc == 1
    one_line_error(err, str(scene), "focal lengths fx, fy > 0")
    assert not (tmp_path / "b").exists()

    # per-frame NaN / zero intrinsics: the frames are skipped and counted with the reason
    class Frames:
        name = "mem"
        skipped_invalid_pose = 0

        def __init__(self, frames):
            self._frames = frames

        def frames(self):
            return iter(self._frames)

    good = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    frames = [Frame(index=i, stamp_ns=i * 1000, color=np.zeros((48, 64, 3), np.uint8),
                    depth=np.ones((48, 64), np.float32), pose=np.eye(4),
                    K=good if i % 2 == 0 else np.full((3, 3), np.nan) if i == 1 else np.zeros((3, 3)))
              for i in range(4)]
    rep = bagio.convert_scene(Frames(frames), tmp_path / "c")
    assert rep.frames == 2 and rep.skipped == {"ConversionError: invalid intrinsics": 2}
    from scim_ros.data import conversions as cv

    for _, _, _, msg in bagio.read_messages(tmp_path / "c", ["/camera/color/camera_info"]):
        cv.camera_info_to_intrinsics(msg)   # every camera info in the bag is valid


def test_convert_reports_colour_frames_without_depth(tmp_path):
    scene = _export(tmp_path, n=5)
    (scene / "depth" / "1.png").unlink()
    (scene / "depth" / "3.png").unlink()
    rc, out, err = run(["convert", str(scene), "-o", str(tmp_path / "b")])
    assert rc == 0, err
    assert "3 frames" in out and "skipped 2 frames" in out and "2 x colour image without a depth image" in out


# ------------------------------------------------------------------------------------------------
# scim train
# ------------------------------------------------------------------------------------------------

def _pseudolabel_bag(path: Path, n: int, same_stamp: bool = False) -> Path:
    from scim_ros.data import bag as bagio
    from scim_ros.data import conversions as cv

    rng = np.random.default_rng(0)
    w = bagio.BagWriter(path).open()
    w.add_topic("/scim/pseudolabels", "sensor_msgs/msg/Image")
    w.add_topic("/camera/color/image_raw", "sensor_msgs/msg/Image")
    for i in range(n):
        stamp = 33_000_000 * (1 if same_stamp else i + 1)
        hdr = cv.make_header(stamp, "camera", backend="rosbags")
        lab = np.ones((32, 40), np.uint16)
        lab[:, 20:] = 41
        w.write("/camera/color/image_raw", (i + 1) * 1000,
                cv.numpy_to_image(rng.integers(0, 255, (32, 40, 3), dtype=np.uint8), "rgb8", hdr, backend="rosbags"))
        w.write("/scim/pseudolabels", (i + 1) * 1000 + 1, cv.numpy_to_image(lab, "mono16", hdr, backend="rosbags"))
    w.add_topic("/scim/pseudolabels/classes", "std_msgs/msg/String")
    w.write("/scim/pseudolabels/classes", 10**10,
            cv.msg_types("rosbags").String(data=json.dumps({"41": {"name": "c1", "kind": "novel"}})))
    return w.close()


TRAIN = ["--epochs", "1", "--crop", "16", "--batch-size", "4", "--no-train-backbone", "--no-progress", "--threads",
         "1", "--distill", "0"]


def test_train_duplicate_stamps_are_counted_and_refused_clearly(tmp_path):
    bag = _pseudolabel_bag(tmp_path / "pl", 20, same_stamp=True)
    base = tiny_checkpoint(tmp_path / "base.pt")
    rc, out, err = run(["train", str(bag), "--model", str(base), "-o", str(tmp_path / "a.pt"), *TRAIN])
    assert rc == 1
    assert "19 pseudo-labels, 19 colour frames" in out   # reported as duplicates
    one_line_error(err, "1 pseudo-labelled frame(s)", "BatchNorm needs at least 2")
    assert not (tmp_path / "a.pt").exists()


def test_train_read_only_output_folder(tmp_path, read_only):
    bag = _pseudolabel_bag(tmp_path / "pl", 4)
    base = tiny_checkpoint(tmp_path / "base.pt")
    parent = read_only(tmp_path / "ro")
    rc, _, err = run(["train", str(bag), "--model", str(base), "-o", str(parent / "a.pt"), *TRAIN])
    assert rc == 1
    one_line_error(err, f"cannot write {parent / 'a.pt'}")
    assert denied(err), err


def test_train_full_disk(tmp_path, monkeypatch):
    from scim_ros.perception import segmentation as seg

    bag = _pseudolabel_bag(tmp_path / "pl", 6)
    base = tiny_checkpoint(tmp_path / "base.pt")

    def full(obj, path):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(seg, "atomic_torch_save", full)
    rc, _, err = run(["train", str(bag), "--model", str(base), "-o", str(tmp_path / "a.pt"), *TRAIN])
    assert rc == 1
    one_line_error(err, f"cannot write {tmp_path / 'a.pt'}", "No space left on device")
    assert not (tmp_path / "a.pt").exists()


def test_train_never_writes_over_its_model_or_an_existing_output(tmp_path):
    bag = _pseudolabel_bag(tmp_path / "pl", 4)
    base = tiny_checkpoint(tmp_path / "base.pt")
    before = base.read_bytes()
    (tmp_path / "link.pt").symlink_to(base)
    for out in (base, tmp_path / "link.pt"):
        for extra in ([], ["--overwrite"], ["--resume"]):
            rc, _, err = run(["train", str(bag), "--model", str(base), "-o", str(out), *extra, *TRAIN])
            assert rc == 1
            one_line_error(err, "is the base model itself")
    other = tmp_path / "other.pt"
    other.write_bytes(b"mine")
    for extra in ([], ["--resume"]):   # --resume continues only from a state file; there is none
        rc, _, err = run(["train", str(bag), "--model", str(base), "-o", str(other), *extra, *TRAIN])
        assert rc == 1
        one_line_error(err, f"{other} exists; pass --overwrite")
    assert base.read_bytes() == before and other.read_bytes() == b"mine"


# ------------------------------------------------------------------------------------------------
# scim synth
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("args, needle", [(["--size", "100000x100000"], "width must be in 8..4096"),
                                          (["--size", "64x4"], "height must be in 8..4096"),
                                          (["--frames", "0"], "frames per trajectory must be in 1..100000"),
                                          (["--trajectories", "1000"], "trajectories must be in 1..100")])
def test_synth_sizes_are_checked_up_front(tmp_path, args, needle):
    rc, _, err = run(["synth", "-o", str(tmp_path / "s"), "--seed", "0", *args])
    assert rc == 1
    one_line_error(err, needle)
    assert not (tmp_path / "s").exists()


def test_synth_read_only_output_folder(tmp_path, read_only):
    parent = read_only(tmp_path / "ro")
    rc, _, err = run(["synth", "-o", str(parent), "--seed", "0", "--frames", "2", "--size", "32x24"])
    assert rc == 1
    one_line_error(err, f"cannot write {parent}")
    assert denied(err), err
    assert list(parent.iterdir()) == []


def test_synth_full_disk(tmp_path, monkeypatch):
    from scim_ros.synth import generator

    def full(folder, frame, jpeg_quality=92):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(folder))

    monkeypatch.setattr(generator, "write_frame_files", full)
    rc, _, err = run(["synth", "-o", str(tmp_path / "s"), "--seed", "0", "--frames", "2", "--size", "32x24",
                      "--trajectories", "1", "--threads", "1"])
    assert rc == 1
    one_line_error(err, f"cannot write {tmp_path / 's'}", "No space left on device")
    assert list((tmp_path / "s").iterdir()) == []   # no trajectory folder, no temporary one


# ------------------------------------------------------------------------------------------------
# scim evaluate, scim pretrain
# ------------------------------------------------------------------------------------------------

def test_evaluate_corrupt_prediction_png(tmp_path):
    scene = _export(tmp_path, n=2)
    pred = tmp_path / "pred"
    pred.mkdir()
    (pred / "0.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    rc, _, err = run(["evaluate", str(scene), "--pred", str(pred)])
    assert rc == 1
    one_line_error(err, str(pred / "0.png"), "not a readable PNG")


def test_evaluate_refuses_a_checkpoint_with_nan_weights(tmp_path):
    import torch

    from scim_ros.perception import segmentation as seg

    ckpt = tiny_checkpoint(tmp_path / "m.pt")
    obj = torch.load(ckpt, weights_only=True)
    name = next(k for k, v in obj["state_dict"].items() if v.is_floating_point() and "layer2" in k)
    obj["state_dict"][name].view(-1)[3] = float("nan")
    seg.atomic_torch_save(obj, ckpt)
    scene = _export(tmp_path, n=2)
    rc, _, err = run(["evaluate", str(scene), "--model", str(ckpt)])
    assert rc == 1
    one_line_error(err, str(ckpt), "non-finite weights", name)


@pytest.mark.parametrize("content", [b"", b"not a torch file", "dict"])
def test_pretrain_resume_from_a_damaged_state(tmp_path, content):
    import torch

    out = tmp_path / "m.pt"
    last = out.with_name(out.name + ".last")
    if content == "dict":
        torch.save({"iteration": 3}, last)
    else:
        last.write_bytes(content)
    rc, _, err = run(["pretrain", "--config", "smoke", "-o", str(out), "--resume", "--no-progress"])
    assert rc == 1
    one_line_error(err, f"resume state {last}", "delete it or drop --resume")
    assert not out.exists()

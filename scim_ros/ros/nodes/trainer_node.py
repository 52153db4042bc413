"""Trainer node (paper step 6, offline): fine-tune the network on a recorded pseudo-label bag.

Reads a rosbag2 (``bag``) with ``/scim/pseudolabels`` + ``/camera/color/image_raw`` (matched by
header stamp) and the class table (``/scim/pseudolabels/classes`` in the bag, or ``classes_file``),
extends the base model's last layer by the novel classes and fine-tunes it
(``core.training.Trainer``), writing the adapted checkpoint to ``out`` (atomically, best held-out
epoch). Progress (epoch by epoch) goes to ``/scim/status``; the node exits when done (exit code 0,
status ``done``) or failed (exit code 1, status ``failed`` with the reason).
"""

from __future__ import annotations

import threading
import time
import traceback
from typing import Any

from rclpy.node import Node

from scim_ros import settings
from scim_ros.ros import runtime
from scim_ros.ros.params import declare
from scim_ros.ros.settings import node_settings

NODE_NAME = "trainer"

PARAMS = node_settings(NODE_NAME)


class TrainerNode(Node):
    """Thin shell around ``core.training``: runs once in a worker thread, then sets :attr:`done`."""

    def __init__(self, **node_kwargs: Any) -> None:
        super().__init__(NODE_NAME, **node_kwargs)
        self.values = v = declare(self, PARAMS)
        for name in ("bag", "out"):
            if not v[name]:
                raise ValueError(f"parameter {name!r} is required (trainer_node --ros-args -p {name}:=...)")
        self.counters = runtime.Counters()
        self.status = runtime.StatusPublisher(self, counters=self.counters)
        self.done = threading.Event()
        self._stop = threading.Event()
        self.exit_code = 0
        self.result: Any = None
        self.worker = threading.Thread(target=self._run, name="trainer", daemon=True)
        self.worker.start()

    def _config(self) -> Any:
        from scim_ros.adaptation.training import TrainConfig

        return settings.build(TrainConfig, self.values)

    def _log(self, text: str) -> None:
        self.get_logger().info(text)

    def _run(self) -> None:
        from scim_ros.adaptation import training
        from scim_ros.perception import segmentation as seg

        v = self.values
        t0 = time.perf_counter()
        try:
            config = self._config()
            self.status.publish("loading", 0.0, bag=v["bag"])
            ds = training.load_pseudolabel_bag(v["bag"], classes_file=v["classes_file"] or None,
                                               max_frames=int(v["max_frames"]) or None)
            base = v["base_model"] or str(seg.default_checkpoint_path())
            trainer = training.Trainer(base, ds, v["out"], config, progress=False, log=self._log)
            if v["resume"]:
                trainer.resume()
            while trainer.epoch < config.epochs:
                if self._stop.is_set():  # stopped between epochs: the resumable state of the last one is kept
                    return
                self.result = trainer.fit(max_epochs=1)
                last = trainer.history[-1] if trainer.history else {}
                self.status.publish("training", trainer.epoch / config.epochs, epoch=trainer.epoch,
                                    epochs=config.epochs, **{k: float(x) for k, x in last.items() if k != "epoch"})
            if self.result is None:  # resumed after the last epoch
                self.result = trainer.fit(max_epochs=0)
            r = self.result
            self.status.publish("done", 1.0, checkpoint=str(r.checkpoint), best_epoch=r.best_epoch,
                                best_score=float(r.best_score), frames=len(ds), novel_ids=list(trainer.novel_ids),
                                seconds=round(time.perf_counter() - t0, 1))
        except Exception as e:
            if self._stop.is_set():  # the node is being destroyed under the training: shutdown, not a failure
                return
            self.exit_code = 1
            self.get_logger().error(f"training failed: {type(e).__name__}: {e}\n{traceback.format_exc()}")
            self.status.publish("failed", None, error=f"{type(e).__name__}: {e}")
        finally:
            if not self._stop.is_set():
                time.sleep(0.5)  # let the last status go out before the process exits
            self.done.set()

    def close(self) -> None:
        """Stop after the epoch in progress (an epoch is not interrupted: if it outlasts the bound, the process
        ends without it)."""
        self._stop.set()
        self.worker.join(timeout=runtime.JOIN_TIMEOUT_S)


def main(args: list[str] | None = None) -> int:
    return runtime.run_node(TrainerNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())

"""A whole PARL robot in Python with NumPy: it takes part in a round beside
Rust robots, with a ridge-regression policy trained on its own frames.

    parl-numpy-robot --server http://127.0.0.1:50051 --enrollment-key KEY \\
        --name lab-robot --round 1 --data DIR/train --heldout DIR/heldout

What it does with each work item:

* TRAIN_GENERATOR: it trains no generator, so it completes the item with
  ``{"samples": 0}`` and no ENCODER_UPDATE; the cloud averages its peers'.
* UPLOAD_ARTIFACTS: its MAP_BUNDLE (the semantic and instance maps of its
  frames, never the frames), DATASET_STATS and METRICS of its local policy;
  no STYLE_HEAD or DISCRIMINATOR, so the cloud paints its maps in its peers'
  styles and nothing in a style of its own (docs/round.md).
* LABEL: labels the painted frames with its policy (it gets the image sets
  of every style, having none of its own).
* FINE_TUNE: fetches the assisted policy, runs it (NumPy PilotNet) on its
  held-out frames and reports that error beside its own policy's. It does
  not fine-tune: a NumPy robot has no autograd.

At the end it prints one JSON line with what it did and exits 0 when the
round closed, 1 when it failed.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from . import bundle, dataset
from .policy import POLICY_STRIDES, PilotNet, RidgePolicy, mean_absolute_error, policy_preset_of
from .robot import ArtifactKind, Robot, RoundStage, WorkKind, open_channel

K = ArtifactKind


class NumpyRobot:
    def __init__(self, robot: Robot, round_id: int, train: dataset.Dataset, heldout):
        self.robot, self.round_id = robot, round_id
        self.train, self.heldout = train, heldout
        labelled = train.labelled()
        if not labelled:
            raise SystemExit("parl-numpy-robot: the training data has no labelled frame")
        frames = np.stack([s.rgb for s in labelled])
        torques = np.array([s.torque for s in labelled], dtype=np.float32)
        self.policy = RidgePolicy.fit(frames, torques)
        self.heldout_frames = np.stack([s.rgb for s in heldout.labelled()])
        self.heldout_torques = np.array([s.torque for s in heldout.labelled()])
        self.local_mae = mean_absolute_error(
            self.policy.predict(self.heldout_frames), self.heldout_torques
        )
        self.report = {"robot": robot.client_id, "labels": 0, "items": Counter()}

    def handle(self, item) -> None:
        kind = WorkKind.Name(item.kind)
        self.report["items"][kind] += 1
        if item.kind == WorkKind.WORK_KIND_TRAIN_GENERATOR:
            self.robot.complete(item, [], {"samples": 0})
        elif item.kind == WorkKind.WORK_KIND_UPLOAD_ARTIFACTS:
            self.upload_artifacts(item)
        elif item.kind == WorkKind.WORK_KIND_LABEL:
            self.label(item)
        elif item.kind == WorkKind.WORK_KIND_FINE_TUNE:
            self.fine_tune(item)
        else:
            self.robot.fail(item, f"this robot does not do {kind}", permanent=True)

    def upload_artifacts(self, item) -> None:
        mapped = self.train.with_maps()
        maps = bundle.map_bundle(
            self.train.height,
            self.train.width,
            [s.name for s in mapped],
            [s.semantic_png for s in mapped],
            [s.instance_png for s in mapped],
            [s.task for s in mapped] if all(s.task for s in mapped) else None,
        )
        stats = {
            "train_frames": len(self.train.samples),
            "heldout_frames": len(self.heldout.samples),
            "frames_with_maps": len(mapped),
            "train_tasks": dict(Counter(s.task for s in self.train.labelled() if s.task)),
        }
        metrics = {"policy": "local_ridge", "offline_mae": self.local_mae}
        outputs = [
            self.robot.upload(maps, K.ARTIFACT_KIND_MAP_BUNDLE, self.round_id).sha256,
            self.robot.upload(
                json.dumps(stats).encode(), K.ARTIFACT_KIND_DATASET_STATS, self.round_id
            ).sha256,
            self.robot.upload(
                json.dumps(metrics).encode(), K.ARTIFACT_KIND_METRICS, self.round_id
            ).sha256,
        ]
        self.robot.complete(item, outputs, {"bundle_frames": len(mapped)})

    def label(self, item) -> None:
        sha = self.robot.input_of_kind(item, K.ARTIFACT_KIND_GENERATED_IMAGE_SET)
        images = np.stack(bundle.read(self.robot.download(sha)).layer("image"))
        self.report["labels"] += self.robot.submit_labels(item, self.policy.predict(images))

    def fine_tune(self, item) -> None:
        config = self.robot.get_round(self.round_id).config
        sha, tensors = self.robot.fetch_assisted_policy(item)
        assisted = PilotNet(tensors, POLICY_STRIDES[policy_preset_of(config)])
        assisted_mae = mean_absolute_error(
            assisted.predict(self.heldout_frames), self.heldout_torques
        )
        metrics = {
            "policy": "assisted",
            "assisted_policy": sha,
            "fine_tuned": False,
            "offline_mae": assisted_mae,
            "local_offline_mae": self.local_mae,
        }
        self.report["assisted_mae"] = assisted_mae
        self.report["local_mae"] = self.local_mae
        out = self.robot.upload(
            json.dumps(metrics).encode(), K.ARTIFACT_KIND_METRICS, self.round_id
        )
        self.robot.complete(item, [out.sha256], {"epochs": 0})


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="parl-numpy-robot", description=__doc__.split("\n")[0])
    parser.add_argument("--server", required=True, help="http://HOST:PORT or https://HOST:PORT")
    parser.add_argument("--ca-cert", type=Path, help="CA certificate of a TLS server")
    parser.add_argument("--enrollment-key", required=True)
    parser.add_argument("--name", required=True)
    parser.add_argument("--round", type=int, required=True, dest="round_id")
    parser.add_argument("--data", type=Path, required=True, help="training frames (ours format)")
    parser.add_argument("--heldout", type=Path, required=True, help="held-out frames (ours)")
    parser.add_argument("--state", type=Path, help="where to keep the robot's identity (0600)")
    args = parser.parse_args(argv)
    try:
        train, heldout = dataset.read(args.data), dataset.read(args.heldout)
    except dataset.DatasetError as e:
        print(f"parl-numpy-robot: {e}", file=sys.stderr)
        return 2
    channel = open_channel(args.server, args.ca_cert)
    if args.state and args.state.exists():
        robot = Robot.load(channel, args.state)
    else:
        robot = Robot.register(channel, args.enrollment_key, args.name)
        if args.state:
            robot.save(args.state)
    worker = NumpyRobot(robot, args.round_id, train, heldout)
    robot.join_round(args.round_id)
    for item in robot.work(args.round_id):
        worker.handle(item)
    final = robot.get_round(args.round_id)
    worker.report["stage"] = final.stage
    worker.report["failure_reason"] = final.failure_reason
    print(json.dumps(worker.report, default=dict), flush=True)
    return 0 if final.stage == RoundStage.ROUND_STAGE_CLOSED else 1


if __name__ == "__main__":
    sys.exit(main())

"""Label error of a `parl demo` run's labelling farm, by the task type of each map's source
frame, under the aggregation the run used and recomputed from its stored votes under equal and
experience weights (docs/round.md, "POLICY_TRAINING").

    python3 bench/label_aggregation.py DEMO_OUT_DIR

The truth is the recorded torque of each augmented map's source frame (the demo keeps every
robot's training set under DIR/robots/); the votes come from the round's LABEL_SET in
DIR/parl.db. Standard library only.
"""

import collections
import csv
import json
import sqlite3
import sys

LABEL_SET, AUGMENTED_MAP_SET = 10, 8  # parl.v1.ArtifactKind
BOUND, MIN_LABELLERS = 0.1, 2


def blob(db, kind):
    (sha,) = db.execute(
        "select sha256 from artifacts where kind=? and robot_id is null order by id desc limit 1",
        (kind,),
    ).fetchone()
    (upload,) = db.execute("select upload_id from blobs where sha256=?", (sha,)).fetchone()
    chunks = db.execute(
        "select data from upload_chunks where upload_id=? order by byte_offset", (upload,)
    )
    return b"".join(row[0] for row in chunks)


def weighted_median(votes):
    """votes: (torque, weight) sorted by torque."""
    total, below = sum(w for _, w in votes), 0
    for i, (torque, weight) in enumerate(votes):
        below += weight
        if 2 * below > total:
            return torque
        if 2 * below == total:
            return (torque + votes[i + 1][0]) / 2
    return None


def aggregate(votes):
    """The farm's rule: weighted median, inliers within BOUND, strict weight majority,
    weighted inlier mean. votes: (torque, weight)."""
    votes = sorted(votes)
    if len(votes) < MIN_LABELLERS:
        return None
    m = weighted_median(votes)
    inliers = [(t, w) for t, w in votes if abs(t - m) <= BOUND]
    if 2 * sum(w for _, w in inliers) <= sum(w for _, w in votes):
        return None
    return sum(t * w for t, w in inliers) / sum(w for _, w in inliers)


def main(out):
    db = sqlite3.connect(f"{out}/parl.db")
    labels = json.loads(blob(db, LABEL_SET))
    bundle = blob(db, AUGMENTED_MAP_SET)
    n = int.from_bytes(bundle[8:12], "little")
    sources = json.loads(bundle[12 : 12 + n])["source"]
    robots = dict(db.execute("select id, name from robots"))
    truth, frames = {}, collections.defaultdict(collections.Counter)
    for rid, name in robots.items():
        with open(f"{out}/robots/{name}/train/labels.csv") as f:
            for row in csv.DictReader(f):
                truth[f"r{rid}/{row['frame'].rsplit('.', 1)[0]}"] = float(row["torque"])
                frames[rid][row["task"]] += 1
    rules = {
        "as stored": lambda m, task: m["label"],
        "equal weights": lambda m, task: aggregate([(v["torque"], 1) for v in m["votes"]]),
        "experience (source task)": lambda m, task: aggregate(
            [(v["torque"], 1 + frames[v["robot"]][task]) for v in m["votes"]]
        ),
    }
    print(f"{out}: weighting as stored {labels.get('weighting', 'equal')}")
    print("| rule | source task | maps | kept | label MAE | off by > 0.1 |")
    print("|---|---|---:|---:|---:|---:|")
    for name, rule in rules.items():
        acc = collections.defaultdict(lambda: [0, 0, 0.0, 0])
        for m, src in zip(labels["maps"], sources):
            t = truth.get(m["frame"])
            if t is None:
                continue
            a = acc[src.get("task")]
            a[0] += 1
            label = rule(m, src.get("task"))
            if label is not None:
                a[1] += 1
                a[2] += abs(label - t)
                a[3] += abs(label - t) > 0.1
        for task in sorted(acc, key=str):
            maps, kept, err, wrong = acc[task]
            print(
                f"| {name} | {task} | {maps} | {kept} | {err / max(kept, 1):.4f} | "
                f"{100 * wrong / max(kept, 1):.1f} % |"
            )


if __name__ == "__main__":
    main(sys.argv[1])
